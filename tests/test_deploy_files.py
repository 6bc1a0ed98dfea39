"""The deployment files (deploy/docker, deploy/compose.yaml, deploy/k8s) against the Kubernetes
schemas (offline, ``kubernetes-validate``), against each other (names, mounts, secrets) and
against zforce's own CLI parser: every container command line must parse and resolve, so the
files cannot drift from the CLI. Nothing here needs a Docker daemon or a cluster; ``kubectl
kustomize`` is used where the binary exists."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from zforce.common.config import ConfigError
from zforce.deploy import cli
from tests.helpers import REPO

DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
KUBERNETES_VERSIONS = ("1.28", kubernetes_validate.utils.latest_version())  # the oldest we claim, the newest
ROLES = {"router", "learner", "record", "actor"}
CERT_ROLE = {"router": "router", "learner": "learner", "record": "recorder", "actor": "actor"}
POD_NAME = "actor-5d8f7b9c6d-x7k2p"   # what a Deployment's pod is called


def manifests() -> list[tuple[str, dict]]:
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name != "kustomization.yaml":
            out += [(path.name, doc) for doc in yaml.safe_load_all(path.read_text()) if doc]
    return out


def kustomization() -> dict:
    return yaml.safe_load((K8S / "kustomization.yaml").read_text())


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def pod_specs() -> list[tuple[str, dict]]:
    return [(doc["metadata"]["name"], doc["spec"]["template"]["spec"]) for _, doc in manifests()
            if doc["kind"] == "Deployment"]


# ------------------------------------------------------------------------------ the command lines
def k8s_value(env: dict, configmaps: dict) -> str:
    source = env.get("valueFrom")
    if source is None:
        return env["value"]
    if "fieldRef" in source:
        assert source["fieldRef"]["fieldPath"] == "metadata.name", env
        return POD_NAME
    ref = source["configMapKeyRef"]
    return configmaps[ref["name"]][ref["key"]]


def k8s_commands() -> list[tuple[str, list[str], dict]]:
    """(where, argv with $(VAR) expanded as the kubelet does, the container)."""
    configmaps = {doc["metadata"]["name"]: doc["data"] for _, doc in manifests() if doc["kind"] == "ConfigMap"}
    out = []
    for name, spec in pod_specs():
        for container in spec["containers"]:
            assert "command" not in container, "the image's entry point (zforce) runs; args are its arguments"
            env = {e["name"]: k8s_value(e, configmaps) for e in container.get("env", [])}
            argv = [re.sub(r"\$\((\w+)\)", lambda m: env[m[1]], arg) for arg in container["args"]]
            out.append((f"k8s {name}/{container['name']}", argv, container))
    return out


def compose_commands() -> list[tuple[str, list[str], dict]]:
    """(where, argv with ${VAR:-default} interpolated as compose does with VAR unset, the service)."""
    out = []
    for name, service in compose()["services"].items():
        argv = [re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: m[2], arg) for arg in service["command"]]
        assert not any("$" in arg for arg in argv), (name, argv)
        out.append((f"compose {name}", argv, service))
    return out


COMMANDS = k8s_commands() + compose_commands()


@pytest.mark.parametrize("where,argv", [(w, a) for w, a, _ in COMMANDS], ids=[w for w, _, _ in COMMANDS])
def test_every_container_command_line_is_accepted_by_the_cli(where, argv, capsys):
    try:
        args = cli.build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"{where}: zforce {' '.join(argv)}: {capsys.readouterr().err.strip()}")
    if hasattr(args, "config"):
        config = cli._resolve(args)  # the preset exists, every --set is a real key
        assert config.name
    if args.command == "actor":
        assert cli.actor_name(args.name, args.new_incarnation).startswith(args.name or "")
    if args.command in ROLES:  # every role on the bus over TLS, through the router
        assert "--tls" in argv and argv[argv.index("--tls") + 1] == "/certs", where
        if args.command == "router":
            assert args.listen == ["tls/0.0.0.0:7447"], where
        else:
            assert args.connect == ["tls/router:7447"] and args.mode == "client", where


def test_the_files_run_every_role():
    for commands in (k8s_commands(), compose_commands()):
        assert ROLES <= {argv[0] for _, argv, _ in commands}
    assert "certs" in {argv[0] for _, argv, _ in compose_commands()}  # compose makes the certificates


# ------------------------------------------------------------------------------ Kubernetes
@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_every_manifest_validates_against_the_kubernetes_schemas(version):
    docs = manifests()
    assert {doc["kind"] for _, doc in docs} >= {"Deployment", "Service", "PersistentVolumeClaim", "ConfigMap"}
    for name, doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{name}: {doc['kind']} {doc['metadata']['name']}: {exc.message} at {list(exc.path)}")


def test_the_kustomization_holds_every_manifest_and_the_secrets_and_claims_they_use():
    kust = kustomization()
    assert sorted(kust["resources"]) == sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
    secrets = {s["name"]: s["files"] for s in kust["secretGenerator"]}
    claims = {doc["metadata"]["name"] for _, doc in manifests() if doc["kind"] == "PersistentVolumeClaim"}
    for where, argv, container in k8s_commands():
        spec = next(spec for name, spec in pod_specs() if container in spec["containers"])
        volumes = {v["name"]: v for v in spec["volumes"]}
        mounts = {m["mountPath"]: volumes[m["volumeName"] if "volumeName" in m else m["name"]]
                  for m in container["volumeMounts"]}
        # /certs: a Secret with the CA and this role's own certificate and key, nothing more.
        role = CERT_ROLE[argv[0]]
        files = secrets[mounts["/certs"]["secret"]["secretName"]]
        assert sorted(Path(f).name for f in files) == sorted(["ca.pem", f"{role}.pem", f"{role}.key"]), where
        # ... root's files, readable by the pod's user alone (common/bus.py: key_exposure), not 0644.
        context = spec["securityContext"]
        assert mounts["/certs"]["secret"].get("defaultMode") == 0o440, where
        assert context.get("fsGroup") == context["runAsUser"], where
        if argv[0] in ("learner", "record"):  # the run folder on the persistent volume
            assert mounts["/runs"]["persistentVolumeClaim"]["claimName"] in claims, where
            assert argv[argv.index("--run-dir") + 1].startswith("/runs/"), where
        assert container["resources"]["requests"].keys() >= {"cpu", "memory"}, where


def test_selectors_and_the_router_service_match_their_pods():
    docs = manifests()
    pods = {doc["metadata"]["name"]: doc["spec"]["template"] for _, doc in docs if doc["kind"] == "Deployment"}
    for _, doc in docs:
        if doc["kind"] == "Deployment":
            labels = doc["spec"]["template"]["metadata"]["labels"]
            assert doc["spec"]["selector"]["matchLabels"].items() <= labels.items(), doc["metadata"]["name"]
    service = next(doc for _, doc in docs if doc["kind"] == "Service" and doc["metadata"]["name"] == "router")
    matched = [name for name, pod in pods.items() if service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()]
    assert matched == ["router"]
    ports = {p["name"]: p["containerPort"] for c in pods["router"]["spec"]["containers"] for p in c["ports"]}
    assert [(p["port"], ports[p["targetPort"]]) for p in service["spec"]["ports"]] == [(7447, 7447)]
    actor = pods["actor"]["spec"]["containers"][0]
    assert "$(POD_NAME)" in actor["args"] and "--new-incarnation" in actor["args"]


def test_actor_names_take_pod_names_and_refuse_what_cannot_be_a_key():
    assert cli.actor_name(POD_NAME, False) == POD_NAME
    first, second = cli.actor_name(POD_NAME, True), cli.actor_name(POD_NAME, True)
    assert first.startswith(POD_NAME + ".") and first != second  # a restart is a new incarnation
    assert cli.actor_name("a0.0", False) == "a0.0" and cli.actor_name(None, False).startswith("x")
    for bad in ("a/b", "a*", "**", "", "-a", "a b", "x" * 254, "a$b"):
        with pytest.raises(ConfigError, match="--name"):
            cli.actor_name(bad, False)


def test_learner_resume_existing_resumes_only_where_a_learner_ran(tmp_path, monkeypatch):
    import zforce.learner.shell as shell

    calls = []
    monkeypatch.setattr(shell, "run", lambda config, run_dir, learner_id, resume: calls.append(resume) or 0)
    argv = ["learner", "debug", "--run-dir", str(tmp_path), "--resume-existing"]
    assert cli.main(argv) == 0
    (tmp_path / "checkpoints").mkdir()
    assert cli.main(argv) == 0
    assert calls == [False, True]


def test_kustomize_renders_manifests_that_validate(tmp_path):
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("no kubectl binary")
    copy = tmp_path / "k8s"
    shutil.copytree(K8S, copy, ignore=shutil.ignore_patterns("certs"))
    (copy / "certs").mkdir()
    for files in (s["files"] for s in kustomization()["secretGenerator"]):
        for name in files:
            (copy / name).write_text("not a real certificate\n")
    result = subprocess.run([kubectl, "kustomize", str(copy)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    docs = [doc for doc in yaml.safe_load_all(result.stdout) if doc]
    assert {doc["kind"] for doc in docs} >= {"Namespace", "Secret", "Deployment", "Service", "PersistentVolumeClaim"}
    for doc in docs:
        assert doc["metadata"].get("namespace", "zforce") == "zforce" or doc["kind"] == "Namespace"
        kubernetes_validate.validate(doc, KUBERNETES_VERSIONS[-1], strict=True)


# ------------------------------------------------------------------------------ compose, Docker
def test_compose_file_runs_a_scalable_run_with_its_folder_on_a_volume_and_certs_mounted():
    spec = compose()
    services = spec["services"]
    assert set(services) == {"router", "learner", "recorder", "actor", "certs"}
    actor = services["actor"]
    # --scale actor=N: no fixed container name, no host port.
    assert "container_name" not in actor and "ports" not in actor
    assert "runs" in spec["volumes"]
    for where, argv, service in compose_commands():
        if argv[0] == "certs":
            assert "setup" in service["profiles"]  # not started by `up`
            continue
        mounts = {volume.split(":")[1]: volume.split(":")[0] for volume in service["volumes"]}
        role = CERT_ROLE[argv[0]]
        assert {p for p in mounts if p.startswith("/certs/")} == {f"/certs/{f}" for f in ("ca.pem", f"{role}.pem", f"{role}.key")}, where
        if argv[0] in ("learner", "record"):
            assert mounts["/runs"] == "runs", where
        assert service["build"]["dockerfile"] == "deploy/docker/Dockerfile"
        assert (DEPLOY / service["build"]["context"] / service["build"]["dockerfile"]).is_file()


def test_the_dockerfile_installs_zforce_as_its_entry_point():
    text = (DEPLOY / "docker" / "Dockerfile").read_text()
    assert re.search(r'^ENTRYPOINT \["zforce"\]$', text, re.M)
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["zforce"] == "zforce.deploy.cli:main"
    for source in re.findall(r"^COPY (?!--from=)(\S+(?: \S+)*) \S+$", text, re.M):
        for path in source.split():
            assert (REPO / path).exists(), f"COPY {path}: not in the repository"
    assert re.search(r"^ARG VARIANT=cpu$", text, re.M) and "cuda)" in text  # the CUDA variant by build arg


def test_the_wheel_holds_every_module_and_data_file(tmp_path):
    """What `pip install .` (the image) installs: a non-editable wheel, built here. An editable
    install finds subpackages the `packages` list forgets; the image's did not (every actor died
    on `import zforce.actors.behaviours`)."""
    package_dir = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    source = tmp_path / "src"  # a copy: setuptools' build/ in the checkout would hide what is missing
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    for folder in {folder.split("/")[0] for folder in package_dir.values()}:
        shutil.copytree(REPO / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(source)], check=True, timeout=300, capture_output=True)
    (wheel,) = tmp_path.glob("zforce-*.whl")
    in_wheel = set(zipfile.ZipFile(wheel).namelist())
    wanted = set()
    for package, folder in package_dir.items():  # deploy/configs is walked twice: a set
        for path in (REPO / folder).rglob("*"):
            relative = path.relative_to(REPO / folder)
            if (path.is_file() and "__pycache__" not in path.parts and path.suffix in (".py", ".toml", ".xml")
                    and relative.parts[0] not in ("docker", "k8s")):
                wanted.add("/".join(package.split(".") + list(relative.parts)))
    assert wanted, "no source files found"
    assert wanted <= in_wheel, f"not in the wheel: {sorted(wanted - in_wheel)}"


def test_certs_owner_gives_the_folder_and_files_to_that_user(tmp_path):
    # compose's certs one-off runs as root with --owner 10001; here, the one uid a test may give.
    out = tmp_path / "certs"
    assert cli.main(["certs", "--out", str(out), "--owner", str(os.getuid())]) == 0
    files = [out, *out.iterdir()]
    assert len(files) == 10 and all(path.stat().st_uid == os.getuid() for path in files)
    assert all((out / f"{role}.key").stat().st_mode & 0o777 == 0o600 for role in ("router", "learner", "recorder", "actor"))


def test_osmesa_beside_triton_is_refused_in_one_line(monkeypatch, capsys):
    # The CUDA image segfaulted (learner exit -11, four times) on MUJOCO_GL=osmesa: refused now.
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object() if name == "triton" else real(name, *a))
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert cli.main(["inspect", "/nonexistent.mcap"]) == 2
    assert "MUJOCO_GL=osmesa beside triton" in capsys.readouterr().err
    monkeypatch.setenv("MUJOCO_GL", "egl")
    cli.check_gl_backend()  # no error


def test_the_image_smoke_scripts_parse_and_expand_args_as_a_kubelet_does():
    # They need a Docker daemon (not in CI); here: they parse, and $(VAR) expands as Kubernetes does.
    subprocess.run(["bash", "-n", str(DEPLOY / "docker" / "smoke.sh")], check=True, timeout=30)
    sys.path.insert(0, str(DEPLOY / "docker"))
    try:
        import k8s_smoke
    finally:
        sys.path.pop(0)
    assert k8s_smoke.expand("--name=$(POD_NAME)", {"POD_NAME": "actor-5f-x"}) == "--name=actor-5f-x"
    assert k8s_smoke.expand("$(UNSET)", {}) == "$(UNSET)"  # the kubelet leaves an unknown reference as is
    assert set(k8s_smoke.manifests()) >= {"kustomization", "Deployment/router", "Deployment/learner",
                                           "Deployment/actor", "ConfigMap/zforce-run"}
