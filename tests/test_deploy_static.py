"""What ships for deployment, checked without a container engine: the Dockerfile (linted by the rules below), the
image's requirements, the compose file (``docker compose config`` where the plugin exists), the nginx config
(``nginx -t``), Prometheus and Grafana provisioning, and the Kubernetes manifests."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from test_deploy_topology import NGINX, NGINX_CONF, render_nginx_conf

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
# read outside ServerSettings (inference.py and text_onnx.py, text_onnx.py, proto.py)
EXTRA_VARIABLES = {"SPEECHMESH_CACHE", "SPEECHMESH_PREBUILT", "SPEECHMESH_PROTO_DIR"}


# --- the Dockerfile ---------------------------------------------------------------------------------------------


@dataclass
class Instruction:
    keyword: str
    args: str
    line: int


@dataclass
class Stage:
    image: str
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]


def parse_dockerfile(text: str) -> tuple[dict[str, str], list[Stage]]:
    """(global ARG defaults, stages): continuation lines joined, comment lines dropped, as Docker reads them."""
    logical: list[tuple[int, str]] = []
    buffer, start = "", 0
    for n, raw in enumerate(text.splitlines(), 1):
        if raw.strip().startswith("#") or (not raw.strip() and not buffer):
            continue
        if not buffer:
            start = n
        if raw.rstrip().endswith("\\"):
            buffer += raw.rstrip()[:-1] + " "
            continue
        logical.append((start, buffer + raw))
        buffer = ""
    args: dict[str, str] = {}
    stages: list[Stage] = []
    for n, line in logical:
        keyword, _, rest = line.strip().partition(" ")
        keyword, rest = keyword.upper(), rest.strip()
        if keyword == "ARG" and not stages:
            name, _, default = rest.partition("=")
            args[name] = default
        elif keyword == "FROM":
            parts = rest.split()
            image = re.sub(r"\$\{(\w+)\}", lambda m: args.get(m[1], m[0]), parts[0])
            stages.append(Stage(image, parts[2] if len(parts) > 2 and parts[1].upper() == "AS" else None))
        else:
            assert stages, f"line {n}: {keyword} before the first FROM"
            stages[-1].instructions.append(Instruction(keyword, rest, n))
    return args, stages


def exec_form(args: str) -> list[str] | None:
    try:
        value = json.loads(args)
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, list) else None


DOCKERFILE = (REPO / "Dockerfile").read_text()
ARGS, STAGES = parse_dockerfile(DOCKERFILE)
FINAL = STAGES[-1]


def test_base_images_are_pinned_to_a_version():
    for stage in STAGES:
        image = stage.image
        if stage.name is None or image in {s.name for s in STAGES}:
            continue  # a stage built on an earlier one
        repo, _, tag = image.rpartition(":")
        assert repo and "/" not in tag, f"{image}: no tag"
        assert tag != "latest" and re.match(r"\d+\.\d+\.\d+", tag), f"{image}: pin a full version, not {tag!r}"


def test_the_image_is_multi_stage_with_a_web_build_and_a_slim_runtime():
    names = [s.name for s in STAGES]
    assert names == ["web", "build", "runtime"], names
    copies_from = [i.args for i in FINAL.all("COPY") if i.args.startswith("--from=")]
    assert copies_from == [
        "--from=build /opt/venv /opt/venv",
        "--from=build /opt/speechmesh /opt/speechmesh",
    ], "the runtime takes only the finished venv and the text model's prebuilt graph"
    web = STAGES[0].all("RUN")[0].args
    assert "npm ci" in web and "npm run" in web and "build" in web and "clients/web/package.json" in web
    build_copies = " ".join(i.args for i in STAGES[1].all("COPY"))
    assert "--from=web /src/service/speechmesh/server/web" in build_copies  # vite's outDir, inside the package


def test_runtime_runs_as_a_non_root_user_with_a_healthcheck_and_both_ports():
    users = FINAL.all("USER")
    assert users, "the runtime stage sets no USER (it would run as root)"
    user = users[-1].args.split(":")[0]
    assert user not in {"root", "0"}, user
    assert users[-1].line > max(i.line for i in FINAL.all("RUN")), "no RUN after USER should need root"
    (health,) = FINAL.all("HEALTHCHECK")
    assert "--start-period=" in health.args
    command = exec_form(health.args.split("CMD", 1)[1].strip())
    assert command and command[0] == "python" and "/healthz" in command[-1] and "urllib" in command[-1]
    exposed = {p for i in FINAL.all("EXPOSE") for p in i.args.split()}
    assert {"8000", "50051"} <= exposed, exposed
    assert exec_form(FINAL.all("ENTRYPOINT")[-1].args) == ["speechmesh"]
    assert exec_form(FINAL.all("CMD")[-1].args) == ["serve"]


def test_runtime_is_configured_only_through_the_environment():
    env = " ".join(i.args for i in FINAL.all("ENV"))
    for pair in ("SPEECHMESH_HOST=0.0.0.0", "SPEECHMESH_PORT=8000", "SPEECHMESH_GRPC_PORT=50051", "HF_HUB_OFFLINE=1"):
        assert pair in env, f"the runtime ENV lacks {pair}"
    assert not FINAL.all("VOLUME"), "no config files to mount: everything is SPEECHMESH_* variables"
    check_variables(re.findall(r"\b(SPEECHMESH_[A-Z_]+)=", env), "Dockerfile")


def test_no_add_of_urls_and_apt_lists_are_cleaned():
    for stage in STAGES:
        for add in stage.all("ADD"):
            assert "://" not in add.args, f"line {add.line}: ADD of a URL (download in a RUN with a checksum)"
        for run in stage.all("RUN"):
            if "apt-get install" in run.args:
                assert "apt-get update" in run.args, f"line {run.line}: install without update in the same layer"
                assert "--no-install-recommends" in run.args and " -y" in run.args, f"line {run.line}"
                assert "rm -rf /var/lib/apt/lists/*" in run.args, f"line {run.line}: apt lists left in the layer"


def test_the_image_installs_the_runtime_lock_and_no_torch():
    runs = " ".join(i.args for i in STAGES[1].all("RUN"))
    assert "pip install --no-deps -r requirements-runtime.lock" in runs and "runtime_requirements.py --check" in runs
    assert "torch" not in runs and "download.pytorch.org" not in runs
    assert "speechmesh.text_onnx" in runs and "speechmesh.server.proto" in runs  # text graph and gRPC stubs built in


def load_runtime_requirements():
    spec = importlib.util.spec_from_file_location("runtime_requirements", DEPLOY / "runtime_requirements.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_runtime_lock_is_the_closure_of_the_runtime_dependencies_and_holds_no_training_stack():
    """requirements-runtime.lock is what `make lock` would write now: regenerate it when pyproject or the lock moves."""
    rr = load_runtime_requirements()
    lock = (REPO / "requirements.lock").read_text()
    names = rr.closure(rr.runtime_roots(), rr.installed_requires())
    committed = (REPO / "requirements-runtime.lock").read_text()
    assert committed == rr.runtime_lock(lock, names), "run `python deploy/runtime_requirements.py --write`"
    kept = {rr.normalize(name) for name, _, _ in rr.parse_lock(committed)}
    assert not kept & {"torch", "transformers", "sentence-transformers", "librosa", "numba", "llvmlite", "triton"}
    assert not {n for n in kept if n.startswith(("nvidia-", "cuda-"))}
    assert {"onnxruntime", "fastapi", "uvicorn", "grpcio", "pocketsphinx", "tokenizers", "usd-core"} <= kept
    versions = {rr.normalize(name): version for name, version, _ in rr.parse_lock(lock)}
    assert all(versions[rr.normalize(n)] == v for n, v, _ in rr.parse_lock(committed))
    # a stale lock is an error that says what to run, and a bare call prints the usage
    with pytest.raises(SystemExit, match="make lock"):
        rr.runtime_lock("numpy==1.0\n", {"numpy", "not-a-package"})
    assert rr.main([]) == 2


# --- .dockerignore ----------------------------------------------------------------------------------------------


def _pattern(p: str) -> re.Pattern:
    out, i = "", 0
    while i < len(p):
        if p.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif p.startswith("**", i):
            out, i = out + ".*", i + 2
        elif p[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif p[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(p[i]), i + 1
    return re.compile(out)


def dockerignore_rules(text: str) -> list[tuple[bool, re.Pattern]]:
    rules = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            negate = line.startswith("!")
            rules.append((negate, _pattern(line.lstrip("!").strip("/"))))
    return rules


def ignored(path: str, rules) -> bool:
    """Docker's reading: the last matching rule wins, and a rule on a folder covers what is inside it."""
    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    result = False
    for negate, pattern in rules:
        if any(pattern.fullmatch(p) for p in prefixes):
            result = not negate
    return result


RULES = dockerignore_rules((REPO / ".dockerignore").read_text())


def test_the_build_context_holds_what_the_dockerfile_copies_and_nothing_generated():
    for stage in STAGES:
        for copy in stage.all("COPY"):
            if copy.args.startswith("--from="):
                continue
            *sources, _ = shlex.split(copy.args)
            for source in sources:
                assert (REPO / source).exists(), f"line {copy.line}: COPY {source}: not in the repository"
                assert not ignored(source, RULES), f"line {copy.line}: COPY {source}: excluded by .dockerignore"
    for needed in ("service/speechmesh/models/default/model.safetensors", "service/speechmesh/server/app.py",
                   "proto/speechmesh/v1/animator.proto", "clients/web/package.json", "clients/web/src/main.ts"):  # fmt: skip
        assert not ignored(needed, RULES), needed
    for junk in (".venv/bin/python", "tests/test_deploy_static.py", "service/speechmesh/__pycache__/cli.cpython-311.pyc",
                 "service/speechmesh/server/web/index.html", "service/speechmesh/_gen/animator_pb2.py",
                 "clients/web/node_modules/three/package.json", ".git/HEAD", "runs/x/model.safetensors"):  # fmt: skip
        assert ignored(junk, RULES), junk


# --- environment variables --------------------------------------------------------------------------------------


def check_variables(names, where: str) -> None:
    from speechmesh.server.settings import ServerSettings

    known = {f"SPEECHMESH_{n.upper()}" for n in ServerSettings.model_fields} | EXTRA_VARIABLES
    unknown = sorted(set(names) - known)
    assert not unknown, f"{where}: {unknown} are not settings (service/speechmesh/server/settings.py)"


# --- compose ----------------------------------------------------------------------------------------------------

COMPOSE_FILE = DEPLOY / "compose.yaml"
COMPOSE = yaml.safe_load(COMPOSE_FILE.read_text())


def compose_command() -> list[str] | None:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    legacy = shutil.which("docker-compose")
    return [legacy] if legacy else None


def test_compose_config_is_valid():
    command = compose_command()
    if command is None:
        pytest.skip("neither `docker compose` nor docker-compose is installed; the structure is checked below")
    done = subprocess.run([*command, "-f", str(COMPOSE_FILE), "config", "-q"], capture_output=True, text=True,
                          cwd=DEPLOY, env={"PATH": "/usr/bin:/bin:/usr/local/bin"}, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr


def test_compose_runs_replicas_behind_nginx_with_prometheus_and_grafana():
    services = COMPOSE["services"]
    assert set(services) == {"speechmesh", "nginx", "prometheus", "grafana"}
    app = services["speechmesh"]
    assert (DEPLOY / app["build"]["context"] / app["build"]["dockerfile"]).resolve() == REPO / "Dockerfile"
    assert re.fullmatch(r"\$\{SPEECHMESH_REPLICAS:-[2-9]\d*\}", str(app["deploy"]["replicas"]))
    assert "ports" not in app, "replicas publish no ports: traffic comes through nginx"
    assert {"8000", "50051"} <= set(app["expose"])
    assert "/readyz" in " ".join(app["healthcheck"]["test"])
    check_variables(app["environment"], "compose.yaml")
    balancer = services["nginx"]
    assert balancer["depends_on"]["speechmesh"]["condition"] == "service_healthy"
    assert {"8080:8080", "50051:50051"} <= set(balancer["ports"])
    assert "./nginx/nginx.conf:/etc/nginx/nginx.conf:ro" in balancer["volumes"]
    for name, service in services.items():
        image = service.get("image", "")
        assert image and not image.endswith(":latest") and ":" in image, f"{name}: pin the image ({image!r})"
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert (DEPLOY / source).exists(), f"{name} mounts {source}, which is not in deploy/"


def test_nginx_config_passes_nginx_t_with_loopback_upstreams(tmp_path):
    if not Path(NGINX).is_file():
        pytest.fail("nginx is not installed (the Makefile's apt list has it: make deps)")
    conf = tmp_path / "nginx.conf"
    conf.write_text(render_nginx_conf(NGINX_CONF.read_text(), http_upstreams=["127.0.0.1:18000", "127.0.0.1:18001"],
                                      grpc_upstreams=["127.0.0.1:15051", "127.0.0.1:15052"],
                                      http_listen="127.0.0.1:18080", grpc_listen="127.0.0.1:15050",
                                      scratch=tmp_path))  # fmt: skip
    done = subprocess.run([NGINX, "-t", "-p", str(tmp_path), "-c", str(conf)], capture_output=True, text=True)
    assert done.returncode == 0 and "test is successful" in done.stderr, done.stderr
    text = NGINX_CONF.read_text()
    assert "grpc_pass grpc://speechmesh_grpc;" in text and re.search(r"listen 50051 http2;", text)
    assert re.search(r"proxy_next_upstream error timeout http_502 http_503 non_idempotent;", text)
    assert re.search(r"grpc_next_upstream error timeout[^;]*;", text)


def test_nginx_config_rendering_fails_loudly_when_the_shipped_file_changes(tmp_path):
    broken = NGINX_CONF.read_text().replace("server speechmesh:8000", "server app:8000")
    with pytest.raises(AssertionError, match="expected exactly one HTTP upstream, found 0"):
        render_nginx_conf(broken, http_upstreams=["127.0.0.1:1"], grpc_upstreams=["127.0.0.1:2"],
                          http_listen="127.0.0.1:3", grpc_listen="127.0.0.1:4", scratch=tmp_path)  # fmt: skip


# --- Prometheus and Grafana -------------------------------------------------------------------------------------


def test_prometheus_discovers_every_replica_by_dns():
    config = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    (job,) = [j for j in config["scrape_configs"] if j["job_name"] == "speechmesh"]
    assert job["metrics_path"] == "/metrics"
    (sd,) = job["dns_sd_configs"]
    assert sd["names"] == ["speechmesh"] and sd["type"] == "A" and sd["port"] == 8000  # the compose service
    assert "speechmesh" in COMPOSE["services"]


def exposed_metric_names() -> set[str]:
    """Every series name one app's registry exposes once it has seen a request, a batch and a stage."""
    from prometheus_client.parser import text_string_to_metric_families

    from speechmesh.server.metrics import Metrics

    m = Metrics()
    m.observe_request("/v1/animate", "POST", 200, 0.1)
    m.batch(2, 0.01)
    m.stage("alignment", 0.05)
    m.completed(1.5)
    m.track_depths(lambda: {"prepare_queue": 0, "preparing": 1, "batch_queue": 0, "pending": 1})
    text = m.render().decode()
    return {s.name for family in text_string_to_metric_families(text) for s in family.samples}


def test_grafana_dashboard_queries_series_the_service_exposes():
    datasource = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())
    (source,) = datasource["datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    provider = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/speechmesh.yaml").read_text())
    mounted = dict(reversed(v.split(":")[:2]) for v in COMPOSE["services"]["grafana"]["volumes"])
    dashboards = DEPLOY / mounted[provider["providers"][0]["options"]["path"]]
    dashboard = json.loads((dashboards / "speechmesh.json").read_text())
    exprs = {p["title"]: [t["expr"] for t in p["targets"]] for p in dashboard["panels"]}
    for panel in dashboard["panels"]:
        assert panel["datasource"]["uid"] == source["uid"], panel["title"]
    names = exposed_metric_names()
    for title, queries in exprs.items():
        for query in queries:
            for metric in re.findall(r"\bspeechmesh_[a-z_]+", query):
                assert metric in names, f"panel {title!r} queries {metric}, which the service does not expose"
    joined = " ".join(q for queries in exprs.values() for q in queries)
    for quantile in ("0.5", "0.95", "0.99"):
        assert f"histogram_quantile({quantile}, sum by (le) (rate(speechmesh_request_seconds_bucket" in joined
    assert "speechmesh_queue_depth" in joined and "speechmesh_batch_size" in joined
    assert "rate(speechmesh_requests_total" in joined


# --- Kubernetes -------------------------------------------------------------------------------------------------


def k8s_objects() -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                out.setdefault(doc["kind"], []).append(doc)
    return out


OBJECTS = k8s_objects()


def container() -> dict:
    (deployment,) = OBJECTS["Deployment"]
    (c,) = deployment["spec"]["template"]["spec"]["containers"]
    return c


def test_deployment_has_probes_resources_and_env():
    (deployment,) = OBJECTS["Deployment"]
    assert deployment["apiVersion"] == "apps/v1"
    pod = deployment["spec"]["template"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= pod["metadata"]["labels"].items()
    c = container()
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    startup = c["startupProbe"]
    assert startup["httpGet"]["path"] == "/healthz" and startup["periodSeconds"] * startup["failureThreshold"] >= 120
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind]), kind
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": 8000, "grpc": 50051}
    names = [e["name"] for e in c["env"]]
    assert "SPEECHMESH_WORKERS" in names  # cpu_count() in a pod is the node's, not the limit
    (config,) = OBJECTS["ConfigMap"]
    assert c["envFrom"][0]["configMapRef"]["name"] == config["metadata"]["name"]
    check_variables(names + list(config["data"]), "deploy/k8s")
    # the image's user, and time for a graceful shutdown after the preStop pause
    security = pod["spec"]["securityContext"]
    assert security["runAsNonRoot"] and str(security["runAsUser"]) == FINAL.all("USER")[-1].args.split(":")[0]
    grace = float(config["data"]["SPEECHMESH_GRACEFUL_SHUTDOWN_SECONDS"])
    pause = float(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod["spec"]["terminationGracePeriodSeconds"] > grace + pause
    mounts = {m["mountPath"] for m in c["volumeMounts"]}
    cache = re.findall(r"SPEECHMESH_CACHE=(\S+)", DOCKERFILE)[-1]  # the runtime stage's (the build's is its own)
    assert c["securityContext"]["readOnlyRootFilesystem"] and {cache, "/tmp"} <= mounts  # the only writable places


def test_services_reach_the_pods_for_http_and_grpc():
    (deployment,) = OBJECTS["Deployment"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    port_names = {p["name"] for p in container()["ports"]}
    protocols = {}
    for service in OBJECTS["Service"]:
        assert service["spec"]["selector"].items() <= labels.items(), service["metadata"]["name"]
        for port in service["spec"]["ports"]:
            assert port["targetPort"] in port_names
            protocols.setdefault(port["targetPort"], set()).add(port["appProtocol"])
    assert protocols == {"http": {"http"}, "grpc": {"kubernetes.io/h2c"}}


def test_autoscaler_and_disruption_budget_cover_the_deployment():
    (deployment,) = OBJECTS["Deployment"]
    (hpa,) = OBJECTS["HorizontalPodAutoscaler"]
    assert hpa["apiVersion"] == "autoscaling/v2"
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"])
    (metric,) = hpa["spec"]["metrics"]
    assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
    assert 0 < metric["resource"]["target"]["averageUtilization"] <= 100
    assert 2 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    (pdb,) = OBJECTS["PodDisruptionBudget"]
    assert pdb["apiVersion"] == "policy/v1"
    assert (
        pdb["spec"]["selector"]["matchLabels"].items() <= deployment["spec"]["template"]["metadata"]["labels"].items()
    )
    assert pdb["spec"]["minAvailable"] < hpa["spec"]["minReplicas"]  # a drain can always proceed


def test_kustomization_lists_every_manifest():
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    files = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kustomization["resources"]) == files
