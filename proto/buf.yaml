# buf (https://buf.build) configuration of the speechmesh protos; used by the contract tests' breaking-change check
# (tests/contract/test_proto_breaking.py): `buf breaking proto --against '.git#ref=<last tag>,subdir=proto'`.
version: v2
modules:
  - path: .
    # NVIDIA's Audio2Face-3D protos, kept byte for byte as published (their own layout and lint style):
    # speechmesh answers them (service/speechmesh/server/a2f.py) but does not version them.
    excludes:
      - a2f
lint:
  use:
    - STANDARD
  except:
    - SERVICE_SUFFIX  # the service is `Animator` since v1; renaming it would itself be a breaking change
breaking:
  use:
    - FILE
