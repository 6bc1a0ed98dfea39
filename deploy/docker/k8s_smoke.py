"""Run deploy/k8s's pods as Docker containers: each Deployment's pod template as Kubernetes
would start it, without a cluster. What it takes from the manifests, and how:

- each container's ``args`` after the kubelet's ``$(VAR)`` expansion, from its ``env``
  (``configMapKeyRef`` from the ConfigMap, ``fieldRef: metadata.name`` a pod name like a
  Deployment's, ``<deployment>-<hash>-<suffix>``);
- its ``volumeMounts``: a Secret as a folder of the kustomization's ``secretGenerator`` files,
  root's, in the volume's ``defaultMode`` (0644 where it names none) and, with the pod's
  ``fsGroup``, of that group, as the kubelet mounts them; the PersistentVolumeClaim as one
  Docker volume;
- ``runAsUser`` as ``--user``, ``fsGroup`` as ``--group-add``; the containers of one pod share its network (``--network
  container:``); the Service ``router`` as the router pod's network alias.

It checks what the files promise: a run over TLS with the ACL, the learner and the recorder in
one pod on the claim, ``replicas`` actors named after their pods, a third actor scaled in, and
a log that holds every chunk each actor says it sent. What only a cluster does (scheduling,
restarts, probes, the Service's load balancing, kustomize's name suffixes) is not here.

    python deploy/docker/k8s_smoke.py --image zforce:cpu            # after building the image
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

K8S = Path(__file__).resolve().parents[1] / "k8s"
PREFIX = "zforce-k8s"


def docker(*args: str, check: bool = True, timeout: float = 120) -> str:
    result = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args[:3])} ...: {result.stderr.strip()[-500:]}")
    return result.stdout


def manifests() -> dict[str, dict]:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    docs = {}
    for resource in kustomization["resources"]:
        for doc in yaml.safe_load_all((K8S / resource).read_text()):
            docs[f"{doc['kind']}/{doc['metadata']['name']}"] = doc
    return {"kustomization": kustomization, **docs}


def expand(text: str, env: dict[str, str]) -> str:
    """The kubelet's $(VAR) expansion of a container's args."""
    return re.sub(r"\$\(([A-Za-z_][A-Za-z0-9_]*)\)", lambda m: env.get(m.group(1), m.group(0)), text)


class Pods:
    def __init__(self, image: str, config: dict[str, str], work: Path):
        self.docs = manifests()
        self.image = image
        self.configmap = {**self.docs["ConfigMap/zforce-run"]["data"], **config}
        self.network, self.volume = f"{PREFIX}-net", f"{PREFIX}-runs"
        self.started: list[str] = []
        docker("network", "create", self.network)
        docker("volume", "create", self.volume)
        self.secrets = {}
        for secret in self.docs["kustomization"]["secretGenerator"]:
            folder = work / secret["name"]
            folder.mkdir()
            for name in secret["files"]:
                shutil.copy(K8S / name, folder / Path(name).name)
                os.chmod(folder / Path(name).name, 0o644)  # a Secret volume's default mode (start() sets the volume's)
            self.secrets[secret["name"]] = folder

    def start(self, deployment: str, pod: str) -> list[str]:
        """The pod ``pod`` of Deployment ``deployment``: its containers, running."""
        spec = self.docs[f"Deployment/{deployment}"]["spec"]["template"]["spec"]
        user = spec.get("securityContext", {}).get("runAsUser")
        group = spec.get("securityContext", {}).get("fsGroup")
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        names = []
        for n, container in enumerate(spec["containers"]):
            env = {}
            for var in container.get("env", []):
                source = var.get("valueFrom", {})
                if "configMapKeyRef" in source:
                    env[var["name"]] = self.configmap[source["configMapKeyRef"]["key"]]
                elif source.get("fieldRef", {}).get("fieldPath") == "metadata.name":
                    env[var["name"]] = pod
                else:
                    env[var["name"]] = var["value"]
            args = [expand(a, env) for a in container["args"]]
            name = f"{PREFIX}-{pod}-{container['name']}"
            cmd = ["run", "-d", "--name", name]
            cmd += ["--hostname", pod, "--network", self.network, "--network-alias", deployment] if n == 0 else \
                ["--network", f"container:{names[0]}"]  # one pod, one network namespace
            if user is not None:
                cmd += ["--user", str(user)]
            if group is not None:
                cmd += ["--group-add", str(group)]
            for mount in container.get("volumeMounts", []):
                volume = volumes[mount["name"]]
                ro = ":ro" if mount.get("readOnly") else ""
                if "secret" in volume:
                    folder = self.secrets[volume["secret"]["secretName"]]
                    for file in folder.iterdir():  # as the kubelet: the volume's mode, the pod's fsGroup
                        mode = volume["secret"].get("defaultMode", 0o644)
                        if group is not None:
                            try:
                                os.chown(file, -1, group)
                            except PermissionError:  # not root: readable by all instead (the key warning shows)
                                mode |= 0o444
                        os.chmod(file, mode)
                    cmd += ["-v", f"{folder}:{mount['mountPath']}{ro}"]
                elif "persistentVolumeClaim" in volume:
                    cmd += ["-v", f"{self.volume}:{mount['mountPath']}{ro}"]
            for key, value in env.items():
                cmd += ["-e", f"{key}={value}"]
            docker(*cmd, self.image, *args)
            names.append(name)
            self.started.append(name)
        return names

    def stop(self, names: list[str], grace_s: int) -> None:
        """As the kubelet: SIGTERM, then SIGKILL after the grace period."""
        docker("stop", "-t", str(grace_s), *names, timeout=grace_s + 60)

    def logs(self, name: str) -> str:
        result = subprocess.run(["docker", "logs", name], capture_output=True, text=True, timeout=60)
        return result.stdout + result.stderr

    def watch(self) -> str:
        out = subprocess.run(["docker", "run", "--rm", "--network", self.network, "-v",
                              f"{self.secrets['zforce-tls-recorder']}:/certs:ro", self.image, "watch", "--connect",
                              "tls/router:7447", "--tls", "/certs", "--once"],
                             capture_output=True, text=True, timeout=90)
        return (out.stdout.strip().splitlines() or [""])[-1]

    def close(self) -> None:
        for name in self.started:
            docker("rm", "-f", name, check=False)
        docker("volume", "rm", "-f", self.volume, check=False)
        docker("network", "rm", self.network, check=False)


def wait_for(pods: Pods, text: str, timeout_s: float = 90) -> str:
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        line = pods.watch()
        if text in line and "env steps 0 " not in line:
            return line
        time.sleep(2)
    raise SystemExit(f"k8s smoke: FAILED: no '{text}' in the progress line: {line!r}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--image", default="zforce:cpu")
    parser.add_argument("--config", default="debug", help="the ConfigMap's ZFORCE_CONFIG for this run")
    parser.add_argument("--seconds", type=float, default=10, help="how long all three actors run")
    args = parser.parse_args()
    if (K8S / "certs").exists():
        print("k8s smoke: deploy/k8s/certs exists; move it away first", file=sys.stderr)
        return 2
    subprocess.run([sys.executable, "-m", "zforce.deploy.cli", "certs", "--out", str(K8S / "certs"),
                    "--hosts", "router"], check=True, capture_output=True)
    work = Path(tempfile.mkdtemp())
    pods = Pods(args.image, {"ZFORCE_CONFIG": args.config, "ZFORCE_RUN_DIR": f"/runs/{args.config}"}, work)
    try:
        replicas = pods.docs["Deployment/actor"]["spec"]["replicas"]
        pods.start("router", "router-7c9f6d5b8-x2k4p")
        learner = pods.start("learner", "learner-6b7d9c8f4-q8w2n")
        actors = [pods.start("actor", f"actor-5f8d7c9b6-{s}")[0] for s in ("a1b2c", "d3e4f", "g5h6i")[:replicas]]
        print("  " + wait_for(pods, f"actors {replicas}"))
        actors += [pods.start("actor", "actor-5f8d7c9b6-j7k8l")[0]]  # kubectl scale: one more
        print("  " + wait_for(pods, f"actors {replicas + 1}"))
        time.sleep(args.seconds)
        pods.stop(actors, 60)
        time.sleep(3)
        pods.stop(learner, 120)
        sent = {}
        for name in actors:
            m = re.search(r"actor (\S+) stopped: \d+ env steps, (\d+) chunks", pods.logs(name))
            if not m:
                raise SystemExit(f"k8s smoke: FAILED: {name} did not stop cleanly:\n{pods.logs(name)[-2000:]}")
            sent[m.group(1)] = int(m.group(2))
        recorder = next(line for line in pods.logs(learner[1]).splitlines() if "recorder stopped" in line)
        print("  " + recorder[recorder.index("recorder stopped"):])
        log = json.loads(docker("run", "--rm", "-v", f"{pods.volume}:/runs", args.image, "inspect", "--json",
                                f"/runs/{args.config}"))["actors"]
        for name, chunks in sent.items():
            got = log.get(name, {})
            pod = name.split(".")[0]
            ok = got.get("chunks") == chunks and not got.get("missing_seq") and not got.get("duplicate_seq")
            print(f"  {name} (pod {pod}): sent {chunks}, logged {got.get('chunks')}, "
                  f"missing {len(got.get('missing_seq', []))}")
            if not ok:
                raise SystemExit(f"k8s smoke: FAILED: the log does not hold what {name} sent")
        print("k8s smoke: passed")
        return 0
    finally:
        pods.close()
        shutil.rmtree(K8S / "certs", ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
