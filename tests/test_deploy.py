"""deploy/k8s: every manifest valid against the Kubernetes schemas (kubernetes-validate ships them, so this
runs offline), and in agreement with the code: the probe paths are routes of the app, every CALIDET_* name
is a Settings field (and every Settings field is set), the values pass Settings' checks, the container
port and the uid are the Dockerfile's."""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import kubernetes_validate  # the dev extra
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
DOCKERFILE = (ROOT / "Dockerfile").read_text()
# 1.29: the oldest release the manifests promise to work on; the last: the newest the package knows
VERSIONS = ["1.29.0", "1.33.0", kubernetes_validate.latest_version()]
OTHER_ENV = {"MPLCONFIGDIR", "NUMBA_CACHE_DIR"}  # the only names the pod sets that are not CALIDET_* settings


def _kustomization() -> dict[str, Any]:
    return yaml.safe_load((K8S / "kustomization.yaml").read_text())


SECRET = "secret.example.yaml"  # created by hand (kubectl create secret), never applied from the repo


def _resources() -> dict[str, dict[str, Any]]:
    """kind -> the manifest, for every file the kustomization lists and the example Secret."""
    out: dict[str, dict[str, Any]] = {}
    for name in [*_kustomization()["resources"], SECRET]:
        docs = [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
        assert len(docs) == 1, f"{name}: one resource per file"
        assert docs[0]["kind"] not in out, f"{name}: a second {docs[0]['kind']}"
        out[docs[0]["kind"]] = docs[0]
    return out


@pytest.fixture(scope="module")
def res() -> dict[str, dict[str, Any]]:
    return _resources()


@pytest.fixture(scope="module")
def pod(res) -> dict[str, Any]:
    return res["Deployment"]["spec"]["template"]["spec"]


@pytest.fixture(scope="module")
def container(pod) -> dict[str, Any]:
    (c,) = pod["containers"]
    return c


def _dockerfile(instruction: str) -> str:
    """The argument of the (last) ``instruction`` line of the Dockerfile."""
    found = re.findall(rf"^{instruction}\s+(.+)$", DOCKERFILE, re.M)
    assert found, f"no {instruction} in the Dockerfile"
    return found[-1].strip()


def test_every_file_is_a_listed_resource():
    listed = set(_kustomization()["resources"])
    files = {p.name for p in K8S.glob("*.y*ml")} - {"kustomization.yaml", SECRET}
    assert files == listed
    assert {d["kind"] for d in _resources().values()} == {
        "ConfigMap",
        "Secret",
        "Deployment",
        "Service",
        "HorizontalPodAutoscaler",
        "PodDisruptionBudget",
    }


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind", sorted(_resources()))
def test_valid_against_the_kubernetes_schema(kind, version):
    doc = _resources()[kind]
    kubernetes_validate.validate(doc, version, strict=True)  # strict: unknown fields are errors too


def test_the_validator_catches_mistakes(res):
    bad = copy.deepcopy(res["Deployment"])
    bad["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGet"]["paht"] = "/readyz"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, VERSIONS[-1], strict=True)
    bad = copy.deepcopy(res["HorizontalPodAutoscaler"])
    bad["spec"]["minReplicas"] = "two"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, VERSIONS[-1], strict=True)


def test_probes_are_routes_of_the_app(container):
    from service.app import create_app
    from service.settings import Settings

    paths = create_app(Settings()).openapi()["paths"]
    probes = {k: container[k]["httpGet"] for k in ("startupProbe", "livenessProbe", "readinessProbe")}
    assert probes["readinessProbe"]["path"] == "/readyz"
    assert probes["livenessProbe"]["path"] == probes["startupProbe"]["path"] == "/healthz"
    for name, probe in probes.items():
        assert "get" in paths[probe["path"]], f"{name}: GET {probe['path']} is not a route"
        assert probe["port"] == "http"


def _pod_env(res, container) -> dict[str, str | None]:
    """Every variable the pod gets: the ConfigMap's, the Secret's via secretKeyRef, the literal ones."""
    env: dict[str, str | None] = {}
    for src in container.get("envFrom", []):
        assert src["configMapRef"]["name"] == res["ConfigMap"]["metadata"]["name"]
        env.update(res["ConfigMap"]["data"])
    secret = res["Secret"]
    for e in container.get("env", []):
        if "valueFrom" in e:
            ref = e["valueFrom"]["secretKeyRef"]
            assert ref["name"] == secret["metadata"]["name"]
            env[e["name"]] = secret["stringData"][ref["key"]]
        else:
            env[e["name"]] = e["value"]
    return env


def test_env_names_are_settings_and_every_setting_is_set(res, container):
    from service.settings import Settings

    fields = {f"CALIDET_{name.upper()}" for name in Settings.model_fields}
    env = _pod_env(res, container)
    calidet = {k for k in env if k.startswith("CALIDET_")}
    assert calidet - fields == set(), "not Settings fields"
    assert set(env) - calidet <= OTHER_ENV
    assert fields - calidet == set(), "settings the manifests do not set (configmap.yaml or secret.yaml)"
    assert set(res["Secret"]["stringData"]) == {"CALIDET_ADMIN_TOKEN", "CALIDET_STORE_URL"}
    assert not set(res["ConfigMap"]["data"]) & set(res["Secret"]["stringData"]), "a secret in the ConfigMap"


def test_values_pass_the_settings_checks(res, container, monkeypatch):
    from service.settings import Settings
    from service.store.factory import backend_of

    for k, v in _pod_env(res, container).items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert backend_of(s) == "postgres"  # replicas share one store
    mounts = {m["mountPath"] for m in container["volumeMounts"]}
    assert str(s.state_dir) in mounts, "CALIDET_STATE_DIR is not on a volume"
    docker_env = dict(re.findall(r"(CALIDET_\w+)=(\S+)", DOCKERFILE))
    assert str(s.bundle) == docker_env["CALIDET_BUNDLE"]
    assert str(s.state_dir) == docker_env["CALIDET_STATE_DIR"]
    assert s.execution_providers[-1] == "CPUExecutionProvider"
    # the pod's CPUs are shared out explicitly: os.cpu_count() in a pod is the node's
    cpus = float(container["resources"]["requests"]["cpu"])
    assert s.threads > 0 and s.workers * s.threads <= cpus
    # uvicorn's graceful shutdown and the preStop pause fit in the termination grace period
    pause = int(container["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert (
        s.graceful_shutdown_s + pause
        < res["Deployment"]["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    )


def test_container_port_is_the_images(res, container):
    (port,) = container["ports"]
    expose = int(_dockerfile("EXPOSE").split("/")[0])
    cmd = yaml.safe_load(_dockerfile("CMD"))  # the exec form is a JSON list
    assert port["containerPort"] == expose == int(cmd[cmd.index("--port") + 1])
    svc_port = res["Service"]["spec"]["ports"][0]
    assert svc_port["targetPort"] == port["name"] == "http"
    annotations = res["Deployment"]["spec"]["template"]["metadata"]["annotations"]
    assert int(annotations["prometheus.io/port"]) == expose


def test_runs_as_the_images_user_with_a_read_only_root(pod, container):
    user, group = _dockerfile("USER").split(":")
    assert re.search(rf"groupadd --gid {group} calidet", DOCKERFILE)
    assert re.search(rf"useradd [^\n]*--uid {user} --gid {group} calidet", DOCKERFILE)
    sc, csc = pod["securityContext"], container["securityContext"]
    assert sc["runAsNonRoot"] is True and int(user) != 0
    assert sc["runAsUser"] == int(user) and sc["runAsGroup"] == sc["fsGroup"] == int(group)
    assert csc["readOnlyRootFilesystem"] is True and csc["allowPrivilegeEscalation"] is False
    assert csc["capabilities"]["drop"] == ["ALL"]
    # what the service writes lives on volumes: /tmp (Prometheus multiprocess dir, multipart spools,
    # MPLCONFIGDIR) and the state dir
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    assert "/tmp" in mounts.values() and set(mounts) <= set(volumes)
    assert all("emptyDir" in volumes[n] for n in mounts)
    # numba caches its kernels on that writable /tmp, in the pod and in the image alike
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert env["NUMBA_CACHE_DIR"].startswith("/tmp/") and "NUMBA_CACHE_DIR=/tmp/numba" in DOCKERFILE
    # the image carries the PostgreSQL driver the Secret's CALIDET_STORE_URL needs
    assert re.search(r"pip install [^\n]*\.\[[^\]]*postgres", DOCKERFILE)


def test_selectors_and_targets_agree(res):
    dep = res["Deployment"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    selector = dep["spec"]["selector"]["matchLabels"]
    assert selector.items() <= labels.items()
    assert res["Service"]["spec"]["selector"].items() <= labels.items()
    assert res["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"] == selector
    hpa = res["HorizontalPodAutoscaler"]["spec"]
    assert hpa["scaleTargetRef"] == {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "name": dep["metadata"]["name"],
    }
    assert hpa["minReplicas"] <= dep["spec"]["replicas"] <= hpa["maxReplicas"]
    assert hpa["minReplicas"] >= 2, "one pod would leave no replica during a disruption"
    assert res["PodDisruptionBudget"]["spec"]["maxUnavailable"] < hpa["minReplicas"]
    assert dep["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0
    (image,) = _kustomization()["images"]
    assert dep["spec"]["template"]["spec"]["containers"][0]["image"] == image["name"]


def test_the_image_has_every_package_the_cli_imports():
    """`calidet serve` builds the whole CLI parser, which imports every package's subcommands: an image
    that leaves one out does not start (evaluation/ and reproduce/ once were)."""
    import tomllib

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = {p.rstrip("*") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    copied = set(re.findall(r"^COPY (\w+) \./\1$", DOCKERFILE, re.M))
    assert packages <= copied, f"the Dockerfile does not COPY {sorted(packages - copied)}"
    assert re.search(r"^COPY models/default \./models/default$", DOCKERFILE, re.M)
