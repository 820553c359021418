# buf (https://buf.build) configuration of the speechmesh protos; used by the contract tests' breaking-change check
# (tests/contract/test_proto_breaking.py): `buf breaking proto --against '.git#ref=<last tag>,subdir=proto'`.
version: v2
lint:
  use:
    - STANDARD
  except:
    - SERVICE_SUFFIX  # the service is `Animator` since v1; renaming it would itself be a breaking change
breaking:
  use:
    - FILE
