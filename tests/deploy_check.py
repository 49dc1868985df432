#!/usr/bin/env python3
"""Checks the deployment files (no Docker engine or cluster here): every YAML parses, the
Kubernetes objects have what a fleet needs (gRPC probes on the serving port, PVC, resources,
non-root), compose and systemd match, the Dockerfile installs what the set-up script installs,
and odufinder-server really accepts the shipped configuration files.
Usage: deploy_check.py REPO_ROOT ODUFINDER_SERVER_BINARY"""
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import tomllib

import yaml

root, server = sys.argv[1], sys.argv[2]
errors = []


def check(cond, msg):
    if not cond:
        errors.append(msg)


def load(path):
    with open(os.path.join(root, path)) as f:
        return list(yaml.safe_load_all(f))


# Every YAML file parses.
docs = {}
for dirpath, _, files in os.walk(os.path.join(root, "deploy")):
    for name in files:
        if name.endswith((".yaml", ".yml")):
            rel = os.path.relpath(os.path.join(dirpath, name), root)
            try:
                docs[rel] = load(rel)
            except yaml.YAMLError as e:
                errors.append(f"{rel}: {e}")

k8s = {d["kind"]: d for rel, ds in docs.items() if rel.startswith("deploy/k8s/") for d in ds}
for kind in ("StatefulSet", "Service", "ConfigMap"):
    check(kind in k8s, f"deploy/k8s has no {kind}")

flag_help = subprocess.run([server, "--help"], capture_output=True, text=True).stdout
flags = set(re.findall(r"--([a-z][a-z0-9-]+)", flag_help))

if "StatefulSet" in k8s:
    ss = k8s["StatefulSet"]["spec"]
    pod = ss["template"]["spec"]
    c = pod["containers"][0]
    port = next(p["containerPort"] for p in c["ports"] if p["name"] == "grpc")
    # The kubelet's gRPC probe has no TLS: the probe is the CLI's health check over TLS.
    for probe in ("readinessProbe", "livenessProbe"):
        cmd = c.get(probe, {}).get("exec", {}).get("command", [])
        check(cmd[:2] == ["/usr/local/bin/odufinder", "health"] and f"localhost:{port}" in cmd
              and "--tls-ca" in cmd, f"StatefulSet {probe} is not `odufinder health` over TLS on {port}")
    secret_mounts = {m["mountPath"] for m in c["volumeMounts"]}
    vols = {v["name"]: v for v in pod.get("volumes", [])}
    check("/etc/odufinder/tls" in secret_mounts and "secret" in vols.get("tls", {}),
          "StatefulSet does not mount the TLS secret at /etc/odufinder/tls")
    check("/etc/odufinder/tokens" in secret_mounts and "secret" in vols.get("tokens", {}),
          "StatefulSet does not mount the tokens secret at /etc/odufinder/tokens")
    check("requests" in c.get("resources", {}), "StatefulSet container has no resource requests")
    check(pod.get("securityContext", {}).get("runAsNonRoot") is True, "pod may run as root")
    check(ss.get("volumeClaimTemplates"), "StatefulSet has no volumeClaimTemplates (PVC)")
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    check(mounts.get("library") == "/var/lib/odufinder", "library volume not at /var/lib/odufinder")
    check(any(e["name"] == "OPENCV_IO_MAX_IMAGE_PIXELS" for e in c.get("env", [])),
          "StatefulSet lacks OPENCV_IO_MAX_IMAGE_PIXELS")
    check(any(e["name"] == "GLIBC_TUNABLES" and "glibc.malloc.hugetlb=1" in e["value"]
              for e in c.get("env", [])), "StatefulSet lacks GLIBC_TUNABLES=glibc.malloc.hugetlb=1")
    check(k8s["StatefulSet"]["spec"]["serviceName"] == k8s.get("Service", {}).get("metadata", {}).get("name"),
          "StatefulSet serviceName does not name the Service")
if "Service" in k8s:
    sp = k8s["Service"]["spec"]["ports"][0]
    check(sp["port"] == 50051 and sp["targetPort"] == "grpc", "Service does not expose grpc:50051")

configs = {"deploy/server.toml": open(os.path.join(root, "deploy/server.toml")).read()}
if "ConfigMap" in k8s:
    configs["ConfigMap server.toml"] = k8s["ConfigMap"]["data"]["server.toml"]
for name, text in configs.items():
    cfg = tomllib.loads(text)
    for key in cfg:
        check(key in flags, f"{name}: key '{key}' is not an odufinder-server option")
    # A fleet server: calls from several robots run side by side (docs/FLEET.md).
    check(cfg.get("opencv-threads") == 1, f"{name}: opencv-threads is not 1")
    # Listening beyond loopback: TLS and tokens (docs/SECURITY.md), never --insecure.
    for key in ("tls-cert", "tls-key", "auth-tokens", "backup-dir"):
        check(key in cfg, f"{name}: no {key} (the shipped configs serve TLS with tokens)")
    check(not cfg.get("insecure", False), f"{name}: insecure")

compose = docs.get("deploy/compose.yaml", [{}])[0]
svc = compose.get("services", {}).get("odufinder", {})
check("healthcheck" in svc, "compose service has no healthcheck")
check(any(str(v).endswith(":/var/lib/odufinder") for v in svc.get("volumes", [])),
      "compose does not put the database on a volume")
targets = {sec.get("target") for sec in svc.get("secrets", [])}
for t in ("/etc/odufinder/tls/server.pem", "/etc/odufinder/tls/server.key",
          "/etc/odufinder/tokens/tokens.tsv"):
    check(t in targets, f"compose does not mount the secret {t}")
check("--tls-ca" in svc.get("healthcheck", {}).get("test", []), "compose healthcheck without TLS")

# Replicas (docs/FLEET.md): compose with PostgreSQL and two servers on it; Kubernetes with a
# PostgreSQL StatefulSet and a Deployment of replicas behind a headless Service.
rc = docs.get("deploy/replicas/compose.yaml", [{}])[0].get("services", {})
replica_svcs = [n for n, s in rc.items() if any("postgresql://" in str(a) for a in s.get("command", []))]
check("postgres" in rc and "healthcheck" in rc["postgres"], "replicas compose: no postgres with a healthcheck")
check(len(replica_svcs) >= 2, f"replicas compose: {len(replica_svcs)} servers on PostgreSQL, expected >= 2")
for n in replica_svcs:
    s = rc[n]
    check(s.get("environment", {}).get("PGPASSFILE"), f"replicas compose {n}: no PGPASSFILE")
    check(not any(re.search(r"postgresql://[^@/]*:[^@/]*@", str(a)) for a in s.get("command", [])),
          f"replicas compose {n}: a password in the --db URI")
    check("--tls-ca" in s.get("healthcheck", {}).get("test", []), f"replicas compose {n}: healthcheck without TLS")
    check(s.get("depends_on", {}).get("postgres", {}).get("condition") == "service_healthy",
          f"replicas compose {n}: does not wait for a healthy postgres")
rk = {d["kind"] + "/" + d["metadata"]["name"]: d for rel, ds in docs.items()
      if rel.startswith("deploy/replicas/") and rel != "deploy/replicas/compose.yaml" for d in ds}
check("StatefulSet/odufinder-postgres" in rk, "replicas k8s: no PostgreSQL StatefulSet")
dep = rk.get("Deployment/odufinder-replicas", {}).get("spec", {})
check(dep.get("replicas", 0) >= 2, "replicas k8s: the Deployment runs fewer than 2 replicas")
if dep:
    c = dep["template"]["spec"]["containers"][0]
    args = c.get("args", [])
    check("--db" in args and args[args.index("--db") + 1].startswith("postgresql://"),
          "replicas k8s: --db is not a postgresql:// URI")
    check(not any(re.search(r"postgresql://[^@/]*:[^@/]*@", a) for a in args),
          "replicas k8s: a password in the --db URI")
    check(any(e["name"] == "PGPASSFILE" for e in c.get("env", [])), "replicas k8s: no PGPASSFILE")
    cmd = c.get("readinessProbe", {}).get("exec", {}).get("command", [])
    check(cmd[:2] == ["/usr/local/bin/odufinder", "health"] and "--tls-ca" in cmd,
          "replicas k8s: readiness is not `odufinder health` over TLS")
    check(dep["template"]["spec"].get("securityContext", {}).get("runAsNonRoot") is True,
          "replicas k8s: pod may run as root")
    for a in args:
        if a.startswith("--"):
            check(a[2:] in flags, f"replicas k8s: {a} is not an odufinder-server option")
hs = rk.get("Service/odufinder-replicas", {}).get("spec", {})
check(hs.get("clusterIP") == "None", "replicas k8s: the Service is not headless (clusterIP: None)")

unit = open(os.path.join(root, "deploy/systemd/odufinder.service")).read()
check("ExecStart=/usr/local/bin/odufinder-server" in unit, "systemd unit does not start the server")
check("OPENCV_IO_MAX_IMAGE_PIXELS" in unit, "systemd unit lacks the OpenCV image-size limit")
check("Environment=GLIBC_TUNABLES=glibc.malloc.hugetlb=1" in unit, "systemd unit lacks the huge-page tunable")
check(re.search(r"^User=(?!root)\w+", unit, re.M), "systemd unit runs as root")
check("ExecReload=/bin/kill -HUP $MAINPID" in unit, "systemd unit: reload does not send SIGHUP")

docker = open(os.path.join(root, "Dockerfile")).read()
check(len(re.findall(r"^FROM debian:12", docker, re.M)) == 2, "Dockerfile is not two Debian 12 stages")
check(docker.count("install-deps.sh") >= 4, "Dockerfile stages do not both run scripts/install-deps.sh")
check(re.search(r"^USER (?!root)\w+", docker, re.M), "Dockerfile runs as root")
check("ENV GLIBC_TUNABLES=glibc.malloc.hugetlb=1" in docker, "Dockerfile lacks the huge-page tunable")
check(svc.get("environment", {}).get("GLIBC_TUNABLES") == "glibc.malloc.hugetlb=1",
      "compose lacks the huge-page tunable")
check("HEALTHCHECK" in docker and "odufinder-server" in docker, "Dockerfile: healthcheck or server entrypoint missing")
check('"--tls-ca"' in docker, "Dockerfile healthcheck without TLS")

# The server starts with each shipped configuration (db, listen and the secrets' paths overridden,
# certificates made by scripts/make-certs.sh) and stops on SIGTERM; without the secrets it refuses
# to start, naming the missing file.
for name, text in configs.items():
    with tempfile.TemporaryDirectory() as tmp:
        cfg = os.path.join(tmp, "server.toml")
        open(cfg, "w").write(text)
        port_file = os.path.join(tmp, "port")
        missing = subprocess.run([server, "--config", cfg, "--db", os.path.join(tmp, "m.db")],
                                 capture_output=True, text=True)
        check(missing.returncode == 2 and "/etc/odufinder/tls/server.pem" in missing.stderr,
              f"{name} without its secrets: exit {missing.returncode}, {missing.stderr.strip()}")
        subprocess.run(["bash", os.path.join(root, "scripts/make-certs.sh"), tmp],
                       check=True, capture_output=True)
        open(os.path.join(tmp, "tokens.tsv"), "w").write("# none yet\n")
        p = subprocess.Popen([server, "--config", cfg, "--db", os.path.join(tmp, "l.db"),
                              "--listen", "127.0.0.1:0", "--port-file", port_file,
                              "--tls-cert", os.path.join(tmp, "server.pem"),
                              "--tls-key", os.path.join(tmp, "server.key"),
                              "--auth-tokens", os.path.join(tmp, "tokens.tsv"),
                              "--backup-dir", os.path.join(tmp, "backups"),
                              "--audit-log", os.path.join(tmp, "audit.jsonl")],
                             stderr=subprocess.PIPE, text=True)
        for _ in range(200):
            if os.path.exists(port_file) or p.poll() is not None:
                break
            time.sleep(0.05)
        if p.poll() is not None:
            errors.append(f"server refused {name}: {p.stderr.read()}")
            continue
        p.send_signal(signal.SIGTERM)
        try:
            rc = p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = "timeout"
        check(rc == 0, f"server with {name} exited {rc} on SIGTERM")

if errors:
    print("deploy check FAILED:\n  " + "\n  ".join(errors))
    sys.exit(1)
print(f"deploy check ok: {len(docs)} YAML files, {len(configs)} configs, Dockerfile, systemd unit")
