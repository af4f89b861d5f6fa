#!/usr/bin/env python3
"""Static checks of bi3d-serve's deployment files, called by deploy/check.sh (one subcommand each).

Every subcommand prints what it checked and exits 1 with one line per problem. Nothing here needs
Docker, a cluster or network access. Run from the repository root.
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import json
import os
import re
import sys
import tomllib
from pathlib import Path

import yaml

DEPLOY = Path("deploy")
METRIC_TOKEN = re.compile(r"bi3d_[a-z_]+")
HISTOGRAM_SUFFIX = re.compile(r"_(bucket|sum|count)$")


class Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, msg: str) -> None:
        self.items.append(msg)

    def check(self, cond: bool, msg: str) -> bool:
        if not cond:
            self.add(msg)
        return cond

    def finish(self, ok_msg: str) -> int:
        if self.items:
            for p in self.items:
                print(f"  - {p}")
            return 1
        print(ok_msg)
        return 0


# ------------------------------------------------------------------------------------------------
# Dockerfiles and build context


def dockerfile_instructions(path: Path) -> list[tuple[str, str, int]]:
    """(INSTRUCTION, arguments, line) with continuation lines joined and comments dropped."""
    out, buf, start = [], "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue
        if not buf:
            start = n
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip(), start))
        buf = ""
    return out


def dockerignore_patterns(path: Path) -> list[tuple[bool, re.Pattern]]:
    pats = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        neg = line.startswith("!")
        line = line[1:] if neg else line
        line = line.strip("/")
        rx, i = "", 0
        while i < len(line):
            if line.startswith("**/", i):
                rx += "(?:.*/)?"
                i += 3
            elif line.startswith("**", i):
                rx += ".*"
                i += 2
            elif line[i] == "*":
                rx += "[^/]*"
                i += 1
            elif line[i] == "?":
                rx += "[^/]"
                i += 1
            else:
                rx += re.escape(line[i])
                i += 1
        pats.append((neg, re.compile(rx + "$")))
    return pats


def excluded(rel: str, pats) -> bool:
    """Docker semantics: the last matching pattern wins; a pattern matching a parent excludes it."""
    parts = rel.strip("/").split("/")
    state = False
    for neg, rx in pats:
        for i in range(1, len(parts) + 1):
            if rx.match("/".join(parts[:i])):
                state = not neg
                break
    return state


def cmd_dockerfiles(args) -> int:
    pb = Problems()
    ignore_src = DEPLOY / "docker" / "dockerignore"
    pats = dockerignore_patterns(ignore_src)
    members = tomllib.loads(Path("Cargo.toml").read_text())["workspace"]["members"]

    for rel in ("target/release/x", "model/.venv/bin/python", ".cache/onnxruntime/x", "runs/a/b", ".git/HEAD",
                "server/src/__pycache__/x.pyc", "model/bi3d_model/__pycache__/m.pyc"):
        pb.check(excluded(rel, pats), f"{ignore_src}: does not exclude {rel}")
    for rel in ("models/bi3d-small-synth/manifest.json", "Cargo.lock", "server/src/main.rs", "proto/bi3d/v1/depth.proto"):
        pb.check(not excluded(rel, pats), f"{ignore_src}: excludes {rel}, which the images need")

    files = sorted(p for p in (DEPLOY / "docker").glob("Dockerfile.*") if not p.name.endswith(".dockerignore"))
    pb.check(bool(files), "no deploy/docker/Dockerfile.*")
    for df in files:
        copy = Path(str(df) + ".dockerignore")
        if pb.check(copy.exists(), f"{copy} missing (BuildKit reads it instead of a root .dockerignore)"):
            pb.check(copy.read_text() == ignore_src.read_text(), f"{copy} differs from {ignore_src}: copy it again")
        ins = dockerfile_instructions(df)
        text = df.read_text()
        args_default = {}
        copied = []
        for word, rest, line in ins:
            if word == "ARG" and "=" in rest:
                k, v = rest.split("=", 1)
                args_default.setdefault(k.strip(), v.strip())
            if word in ("COPY", "ADD"):
                if "--from=" in rest:
                    continue
                toks = [t for t in rest.split() if not t.startswith("--")]
                for src in toks[:-1]:
                    copied.append((src, line))
        for src, line in copied:
            matches = glob.glob(src.rstrip("/"))
            if "*" not in src:
                pb.check(bool(matches), f"{df}:{line}: COPY source {src} does not exist in the build context")
            for m in matches:
                pb.check(not excluded(m, pats), f"{df}:{line}: COPY source {m} is excluded by the dockerignore")
        sources = {s.rstrip("/") for s, _ in copied}
        for m in members:
            pb.check(f"{m}/Cargo.toml" in sources, f"{df}: workspace member {m}: {m}/Cargo.toml not copied into the dependency layer")
            pb.check(m in sources, f"{df}: workspace member {m}: sources ({m}/) not copied")
        pb.check("Cargo.lock" in sources, f"{df}: Cargo.lock not copied (cargo build --locked needs it)")

        stages = [rest for word, rest, _ in ins if word == "FROM"]
        # USER of the final stage, following `FROM <earlier stage>` inheritance.
        stage_user: dict[str, str | None] = {}
        final_user, current = None, None
        for word, rest, _ in ins:
            if word == "FROM":
                toks = rest.split()
                base = next(t for t in toks if not t.startswith("--"))
                current = toks[toks.index("AS") + 1] if "AS" in toks else (toks[toks.index("as") + 1] if "as" in toks else None)
                final_user = stage_user.get(base)
            if word == "USER":
                final_user = rest
            if current:
                stage_user[current] = final_user
        pb.check(final_user is not None and final_user.split(":")[0] == "10001", f"{df}: final stage must end on USER 10001 (has {final_user})")
        entry = [rest for word, rest, _ in ins if word == "ENTRYPOINT"]
        pb.check(entry == ['["/usr/local/bin/bi3d-server"]'], f"{df}: ENTRYPOINT must be the exec form [\"/usr/local/bin/bi3d-server\"], got {entry}")
        pb.check(any(w == "STOPSIGNAL" and r == "SIGTERM" for w, r, _ in ins), f"{df}: STOPSIGNAL SIGTERM missing")
        pb.check(any(w == "EXPOSE" and r.split() == ["8000", "8001"] for w, r, _ in ins), f"{df}: EXPOSE 8000 8001 missing")
        pb.check(any(w == "HEALTHCHECK" and "/healthz" in r for w, r, _ in ins), f"{df}: HEALTHCHECK on /healthz missing")
        pb.check("COPY models/bi3d-small-synth/ /opt/bi3d/models/bi3d-small-synth/" in text, f"{df}: default model bundle not copied to /opt/bi3d/models/bi3d-small-synth")

        ort = args_default.get("ORT_VERSION")
        if pb.check(ort is not None, f"{df}: ARG ORT_VERSION missing"):
            pb.check(f"ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.{ort}" in text, f"{df}: ORT_DYLIB_PATH does not name libonnxruntime.so.{ort}")
            for req in re.findall(r"deploy/docker/(onnxruntime-[a-z]+\.requirements\.txt)", text):
                body = (DEPLOY / "docker" / req).read_text()
                pins = re.findall(r"^(onnxruntime(?:-gpu)?)==([0-9.]+)", body, re.M)
                pb.check(len(pins) == 1 and pins[0][1] == ort, f"{req}: must pin exactly one onnxruntime package at {ort}, found {pins}")
                pb.check(len(re.findall(r"--hash=sha256:[0-9a-f]{64}", body)) >= 1, f"{req}: no sha256 hashes")
        print(f"{df}: {len(stages)} stages, {len(copied)} COPY sources from the context, final USER {final_user}")
    return pb.finish(f"Dockerfiles consistent with Cargo.toml members {members}, the build context and ORT {ort}")


# ------------------------------------------------------------------------------------------------
# Kustomize layout


def cmd_kustomize_refs(args) -> int:
    pb = Problems()
    dirs = sorted({p.parent for p in (DEPLOY / "k8s").rglob("kustomization.yaml")})
    for d in dirs:
        k = yaml.safe_load((d / "kustomization.yaml").read_text()) or {}
        refs: list[str] = []
        for r in k.get("resources", []) or []:
            refs.append(r)
        for key in ("patchesStrategicMerge", "components", "crds"):
            refs.extend(k.get(key, []) or [])
        for p in k.get("patches", []) or []:
            if "path" in p:
                refs.append(p["path"])
        for gen in (k.get("configMapGenerator", []) or []) + (k.get("secretGenerator", []) or []):
            refs.extend(gen.get("envs", []) or [])
            for f in gen.get("files", []) or []:
                refs.append(f.split("=", 1)[-1])
        used = set()
        for r in refs:
            target = (d / r).resolve()
            if pb.check(target.exists(), f"{d}/kustomization.yaml: {r} does not exist"):
                if target.is_dir():
                    pb.check((target / "kustomization.yaml").exists(), f"{d}/kustomization.yaml: {r} is a directory without kustomization.yaml")
                used.add(target)
        for f in sorted(d.iterdir()):
            if f.is_file() and f.suffix in (".yaml", ".yml", ".env", ".json") and f.name != "kustomization.yaml":
                pb.check(f.resolve() in used, f"{f} is not referenced by {d}/kustomization.yaml (orphaned)")
        print(f"{d}: {len(refs)} references")
    return pb.finish(f"{len(dirs)} kustomization.yaml files: every reference exists, no orphaned files")


# ------------------------------------------------------------------------------------------------
# Rendered manifests

SERVICE_MONITOR_SCHEMA = {
    # The fields of monitoring.coreos.com/v1 ServiceMonitor this project may use, with their types
    # (a strict subset of the Prometheus Operator CRD; unknown fields are errors, to catch typos).
    "type": "object",
    "required": ["apiVersion", "kind", "metadata", "spec"],
    "additionalProperties": False,
    "properties": {
        "apiVersion": {"const": "monitoring.coreos.com/v1"},
        "kind": {"const": "ServiceMonitor"},
        "metadata": {
            "type": "object",
            "required": ["name"],
            "properties": {
                "name": {"type": "string", "pattern": r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$", "maxLength": 253},
                "namespace": {"type": "string"},
                "labels": {"type": "object", "additionalProperties": {"type": "string"}},
                "annotations": {"type": "object", "additionalProperties": {"type": "string"}},
            },
        },
        "spec": {
            "type": "object",
            "required": ["selector", "endpoints"],
            "additionalProperties": False,
            "properties": {
                "jobLabel": {"type": "string"},
                "targetLabels": {"type": "array", "items": {"type": "string"}},
                "podTargetLabels": {"type": "array", "items": {"type": "string"}},
                "sampleLimit": {"type": "integer", "minimum": 0},
                "namespaceSelector": {
                    "type": "object",
                    "additionalProperties": False,
                    "properties": {"any": {"type": "boolean"}, "matchNames": {"type": "array", "items": {"type": "string"}}},
                },
                "selector": {
                    "type": "object",
                    "additionalProperties": False,
                    "properties": {
                        "matchLabels": {"type": "object", "additionalProperties": {"type": "string"}},
                        "matchExpressions": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "required": ["key", "operator"],
                                "additionalProperties": False,
                                "properties": {
                                    "key": {"type": "string"},
                                    "operator": {"enum": ["In", "NotIn", "Exists", "DoesNotExist"]},
                                    "values": {"type": "array", "items": {"type": "string"}},
                                },
                            },
                        },
                    },
                },
                "endpoints": {
                    "type": "array",
                    "minItems": 1,
                    "items": {
                        "type": "object",
                        "additionalProperties": False,
                        "properties": {
                            "port": {"type": "string"},
                            "targetPort": {"type": ["string", "integer"]},
                            "path": {"type": "string", "pattern": "^/"},
                            "scheme": {"enum": ["http", "https"]},
                            "interval": {"$ref": "#/$defs/duration"},
                            "scrapeTimeout": {"$ref": "#/$defs/duration"},
                            "honorLabels": {"type": "boolean"},
                            "honorTimestamps": {"type": "boolean"},
                            "relabelings": {"type": "array", "items": {"type": "object"}},
                            "metricRelabelings": {"type": "array", "items": {"type": "object"}},
                        },
                    },
                },
            },
        },
    },
    "$defs": {
        # The operator's Duration type.
        "duration": {"type": "string", "pattern": r"^(0|(([0-9]+)y)?(([0-9]+)w)?(([0-9]+)d)?(([0-9]+)h)?(([0-9]+)m)?(([0-9]+)s)?(([0-9]+)ms)?)$"}
    },
}

CRD_KINDS = {("monitoring.coreos.com/v1", "ServiceMonitor")}


def selects(selector: dict, labels: dict) -> bool:
    for k, v in (selector.get("matchLabels") or {}).items():
        if labels.get(k) != v:
            return False
    for e in selector.get("matchExpressions") or []:
        k, op, vals = e["key"], e["operator"], e.get("values") or []
        if op == "In" and labels.get(k) not in vals:
            return False
        if op == "NotIn" and labels.get(k) in vals:
            return False
        if op == "Exists" and k not in labels:
            return False
        if op == "DoesNotExist" and k in labels:
            return False
    return True


# compute capabilities the onnxruntime-gpu 1.31.1 wheel has kernels for (sm_75/80/86/89/90/120, no PTX)
GPU_ARCHITECTURES = {(7, 5), (8, 0), (8, 6), (8, 7), (8, 9), (9, 0), (12, 0)}


def gpu_architectures_ok(affinity: dict) -> bool:
    """Whether a node affinity on GPU feature discovery's compute-capability labels admits only GPUs
    the image has kernels for (no affinity at all is allowed: then the cluster decides)."""
    terms = (((affinity.get("nodeAffinity") or {}).get("requiredDuringSchedulingIgnoredDuringExecution") or {})
             .get("nodeSelectorTerms") or [])
    for term in terms:
        exprs = {e["key"]: e for e in term.get("matchExpressions", [])}
        major = exprs.get("nvidia.com/gpu.compute.major")
        if major is None:
            continue
        if major.get("operator") != "In":
            return False
        minor = exprs.get("nvidia.com/gpu.compute.minor")
        minors = [int(v) for v in minor["values"]] if minor and minor.get("operator") == "In" else list(range(10))
        for mj in (int(v) for v in major["values"]):
            # every (major, minor) the term admits must have kernels; minors the image lacks for a
            # major (8.7 is Jetson Orin, no x86 node) are allowed only when listed exactly
            admitted = {(mj, mn) for mn in minors}
            if minor is None:
                if not any(a in GPU_ARCHITECTURES for a in admitted) or mj in (7, 10, 11):
                    return False
            elif not admitted <= GPU_ARCHITECTURES:
                return False
    return True


def seconds(duration: str) -> float:
    units = {"ms": 0.001, "s": 1, "m": 60, "h": 3600}
    return sum(float(n) * units[u] for n, u in re.findall(r"([0-9.]+)(ms|s|m|h)", duration))


def cmd_split(args) -> int:
    """Rendered multi-document YAML -> standard objects (for kubernetes-validate) + CRD objects."""
    pb = Problems()
    docs = [d for d in yaml.safe_load_all(Path(args.rendered).read_text()) if d]
    std = [d for d in docs if (d.get("apiVersion"), d.get("kind")) not in CRD_KINDS]
    crd = [d for d in docs if (d.get("apiVersion"), d.get("kind")) in CRD_KINDS]
    Path(args.standard).write_text(yaml.safe_dump_all(std, sort_keys=False))
    Path(args.crds).write_text(yaml.safe_dump_all(crd, sort_keys=False))
    for d in docs:
        pb.check(bool(d.get("apiVersion")) and bool(d.get("kind")), f"object without apiVersion/kind: {d.get('metadata')}")
    return pb.finish(f"{args.rendered}: {len(std)} standard objects, {len(crd)} CRD objects ({', '.join(sorted({d['kind'] for d in crd})) or 'none'})")


def check_log_job(pb: "Problems", name: str, j: dict, server: dict, cms: dict, svcs: list[dict]) -> None:
    """The log Job (components/log-job): bi3d-log from the server's image, one index per listed log,
    against a Service of the render, resuming, never selected by the server's Services."""
    jname = j["metadata"]["name"]
    spec = j["spec"]
    pod = spec["template"]
    pspec = pod["spec"]
    jc = pspec["containers"][0]
    pb.check(spec.get("completionMode") == "Indexed", f"{name}: Job {jname} must be an Indexed Job")
    lists = [cms[v["configMap"]["name"]] for v in pspec.get("volumes", []) if "configMap" in v and v["configMap"]["name"] in cms]
    logs = [line for cm in lists for line in cm.get("data", {}).get("logs.txt", "").splitlines() if line.strip()]
    pb.check(bool(logs) and spec.get("completions") == len(logs),
             f"{name}: Job {jname} completions {spec.get('completions')} must equal the {len(logs)} lines of logs.txt")
    pb.check(spec.get("parallelism", 1) <= spec.get("completions", 1), f"{name}: Job {jname} parallelism exceeds completions")
    pb.check("backoffLimitPerIndex" in spec, f"{name}: Job {jname} needs backoffLimitPerIndex (a failed log must not fail the others)")
    pb.check(pspec.get("restartPolicy") == "Never", f"{name}: Job {jname} needs restartPolicy Never (its podFailurePolicy)")
    pb.check(jc.get("image") == server["image"], f"{name}: Job {jname} runs {jc.get('image')}, the server pods run {server['image']}")
    script = " ".join(jc.get("command", []) + jc.get("args", []))
    pb.check("/usr/local/bin/bi3d-log" in script and "--resume" in script, f"{name}: Job {jname} must run bi3d-log with --resume")
    env = {}
    for ef in jc.get("envFrom", []):
        ref = (ef.get("configMapRef") or {}).get("name")
        if pb.check(ref in cms, f"{name}: Job {jname} envFrom references ConfigMap {ref}, which is not in the render"):
            env.update(cms[ref].get("data", {}))
    url = env.get("BI3D_LOG_URL", "")
    host_port = url.split("://", 1)[-1]
    host, _, port = host_port.partition(":")
    pb.check(any(s["metadata"]["name"] == host.split(".")[0] for s in svcs) and port == "8001",
             f"{name}: Job {jname} BI3D_LOG_URL {url!r} must be a Service of the render on its grpc port 8001")
    labels = pod["metadata"].get("labels", {})
    for s in svcs:
        pb.check(not selects({"matchLabels": s["spec"].get("selector", {})}, labels),
                 f"{name}: Service {s['metadata']['name']} selects the Job's pods")
    jsc = pspec.get("securityContext", {})
    csc = jc.get("securityContext") or {}
    pb.check(jsc.get("runAsNonRoot") is True and csc.get("readOnlyRootFilesystem") is True and csc.get("allowPrivilegeEscalation") is False,
             f"{name}: Job {jname} must run as non-root with a read-only root filesystem and no privilege escalation")
    res = jc.get("resources", {})
    pb.check(bool((res.get("requests") or {}).get("cpu")) and bool((res.get("limits") or {}).get("memory")),
             f"{name}: Job {jname} needs a cpu request and a memory limit")


def cmd_semantics(args) -> int:
    """Schema of the CRD objects plus cross-object invariants kubernetes-validate cannot see."""
    import jsonschema

    pb = Problems()
    name = args.name
    docs = [d for d in yaml.safe_load_all(Path(args.rendered).read_text()) if d]
    by_kind: dict[str, list[dict]] = {}
    for d in docs:
        by_kind.setdefault(d["kind"], []).append(d)

    validator = jsonschema.Draft202012Validator(SERVICE_MONITOR_SCHEMA)
    for sm in by_kind.get("ServiceMonitor", []):
        for err in validator.iter_errors(sm):
            path = "/".join(str(p) for p in err.absolute_path)
            pb.add(f"ServiceMonitor {sm['metadata']['name']}: {path}: {err.message}")

    deps = by_kind.get("Deployment", [])
    if not pb.check(len(deps) == 1, f"{name}: expected one Deployment, got {len(deps)}"):
        return pb.finish("")
    dep = deps[0]
    pod = dep["spec"]["template"]
    pod_labels = pod["metadata"].get("labels", {})
    pspec = pod["spec"]
    pb.check(selects(dep["spec"]["selector"], pod_labels), f"{name}: Deployment selector does not match its pod template labels")
    pb.check("replicas" not in dep["spec"], f"{name}: Deployment sets replicas (the HPA owns the count)")
    containers = pspec["containers"]
    c = next((c for c in containers if c["name"] == "bi3d-server"), None)
    if not pb.check(c is not None, f"{name}: no container bi3d-server"):
        return pb.finish("")
    ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
    pb.check(ports == {"http": 8000, "grpc": 8001}, f"{name}: container ports must be http:8000 and grpc:8001, got {ports}")

    # ConfigMap consumed via envFrom, and the shutdown timing invariant.
    cms = {cm["metadata"]["name"]: cm for cm in by_kind.get("ConfigMap", [])}
    env = {}
    for ef in c.get("envFrom", []):
        ref = (ef.get("configMapRef") or {}).get("name")
        if pb.check(ref in cms, f"{name}: envFrom references ConfigMap {ref}, which is not in the render"):
            env.update(cms[ref].get("data", {}))
    pb.check(bool(env), f"{name}: no settings reach the container through envFrom")
    drain = int(env.get("BI3D_DRAIN_DELAY_S", 0))
    grace = int(env.get("BI3D_SHUTDOWN_GRACE_S", 25))
    tgps = pspec.get("terminationGracePeriodSeconds", 30)
    pb.check(tgps > drain + grace, f"{name}: terminationGracePeriodSeconds {tgps} must exceed BI3D_DRAIN_DELAY_S {drain} + BI3D_SHUTDOWN_GRACE_S {grace}")
    pb.check(drain > 0, f"{name}: BI3D_DRAIN_DELAY_S should be > 0 so endpoints are removed before the server stops accepting")
    pb.check(env.get("BI3D_HTTP_ADDR", "0.0.0.0:8000").endswith(":8000") and env.get("BI3D_GRPC_ADDR", "0.0.0.0:8001").endswith(":8001"),
             f"{name}: BI3D_HTTP_ADDR/BI3D_GRPC_ADDR do not match container ports 8000/8001")
    provider = env.get("BI3D_EXECUTION_PROVIDER", "cpu")
    pb.check(provider in ("cpu", "cuda", "tensorrt"), f"{name}: BI3D_EXECUTION_PROVIDER={provider}")
    bad_keys = sorted(k for k in env if not (k.startswith("BI3D_") or k.startswith("CUDA_") or k.startswith("ORT_")))
    pb.check(not bad_keys, f"{name}: unexpected ConfigMap keys {bad_keys}")

    # Probes: readiness /readyz, liveness /healthz, startup /readyz, on the named http port.
    for probe, path in (("readinessProbe", "/readyz"), ("livenessProbe", "/healthz"), ("startupProbe", "/readyz")):
        p = c.get(probe) or {}
        get = p.get("httpGet") or {}
        pb.check(get.get("path") == path and get.get("port") in ("http", 8000), f"{name}: {probe} must GET {path} on port http, got {get}")
    sp = c.get("startupProbe") or {}
    budget = sp.get("periodSeconds", 10) * sp.get("failureThreshold", 3)
    need = {"cpu": 120, "cuda": 600, "tensorrt": 900}.get(provider, 120)
    pb.check(budget >= need, f"{name}: startupProbe allows {budget}s of warm-up, provider {provider} needs >= {need}s")

    # Security context.
    psc = pspec.get("securityContext", {})
    csc = c.get("securityContext", {})
    pb.check(psc.get("runAsNonRoot") is True and psc.get("runAsUser") == 10001, f"{name}: pod must runAsNonRoot as 10001")
    pb.check((psc.get("seccompProfile") or {}).get("type") == "RuntimeDefault", f"{name}: pod seccompProfile must be RuntimeDefault")
    pb.check(csc.get("readOnlyRootFilesystem") is True, f"{name}: readOnlyRootFilesystem must be true")
    pb.check(csc.get("allowPrivilegeEscalation") is False, f"{name}: allowPrivilegeEscalation must be false")
    pb.check((csc.get("capabilities") or {}).get("drop") == ["ALL"], f"{name}: capabilities must drop ALL")
    mounts = {m["mountPath"]: m["name"] for m in c.get("volumeMounts", [])}
    vols = {v["name"]: v for v in pspec.get("volumes", [])}
    pb.check("emptyDir" in vols.get(mounts.get("/tmp", ""), {}), f"{name}: /tmp must be an emptyDir (read-only root filesystem)")
    for path_, vname in mounts.items():
        pb.check(vname in vols, f"{name}: volumeMount {path_} uses undefined volume {vname}")

    # Resources and GPU placement.
    res = c.get("resources", {})
    gpu = (res.get("limits") or {}).get("nvidia.com/gpu")
    if provider in ("cuda", "tensorrt"):
        pb.check(str(gpu) == "1", f"{name}: provider {provider} needs limits nvidia.com/gpu: 1, got {gpu}")
        # the GPU request places the pod; nvidia.com/gpu.present is set by the GPU Operator only, so
        # requiring it leaves pods Pending on a plain device-plugin cluster
        pb.check("nvidia.com/gpu.present" not in (pspec.get("nodeSelector") or {}),
                 f"{name}: nodeSelector nvidia.com/gpu.present (only the GPU Operator sets it; the GPU request places the pod)")
        pb.check("nvidia.com/gpu.present" not in json.dumps(pspec.get("affinity") or {}),
                 f"{name}: affinity on nvidia.com/gpu.present (only the GPU Operator sets it)")
        pb.check(gpu_architectures_ok(pspec.get("affinity") or {}),
                 f"{name}: the node affinity admits GPUs the image has no kernels for (compute capability 7.5, 8.x, 9.0, 12.0 only)")
        pb.check(any(t.get("key") == "nvidia.com/gpu" and t.get("effect") == "NoSchedule" for t in pspec.get("tolerations", [])),
                 f"{name}: GPU pods need a toleration for nvidia.com/gpu NoSchedule")
    else:
        pb.check(gpu is None, f"{name}: CPU provider but the pod requests a GPU")
    pb.check(bool((res.get("requests") or {}).get("cpu")) and bool((res.get("limits") or {}).get("memory")), f"{name}: cpu request and memory limit required")
    if provider == "tensorrt":
        cache = env.get("BI3D_TRT_CACHE_DIR", "/var/cache/bi3d/tensorrt")
        vname = mounts.get(cache)
        # each pod's own cache: a volume shared by writers lets replicas overwrite each other's engines
        pb.check(vname is not None and "emptyDir" in vols.get(vname, {}),
                 f"{name}: TensorRT cache dir {cache} must be an emptyDir of the pod's own (seed it with the tensorrt-shared-cache component)")
        seed = env.get("BI3D_TRT_CACHE_SEED")
        if seed:
            sname = mounts.get(seed)
            smount = next((m for m in c.get("volumeMounts", []) if m["mountPath"] == seed), {})
            pb.check(sname is not None and smount.get("readOnly") is True,
                     f"{name}: BI3D_TRT_CACHE_SEED {seed} must be mounted read-only (only the engine-building Job writes it)")
    claims = {p["metadata"]["name"]: p for p in by_kind.get("PersistentVolumeClaim", [])}
    for v in vols.values():
        if "persistentVolumeClaim" in v:
            pb.check(v["persistentVolumeClaim"]["claimName"] in claims, f"{name}: claim {v['persistentVolumeClaim']['claimName']} not in the render")
    # ReadWriteMany only where it is needed and safe: a claim the serving pods mount read-only and one
    # Job writes (the engine seed); never the default, which stays Pending on block-storage clusters
    jobs = by_kind.get("Job", [])
    for cname, claim in claims.items():
        if "ReadWriteMany" not in claim["spec"].get("accessModes", []):
            continue
        dep_uses = [v for v in vols.values() if (v.get("persistentVolumeClaim") or {}).get("claimName") == cname]
        pb.check(all(v["persistentVolumeClaim"].get("readOnly") is True for v in dep_uses),
                 f"{name}: ReadWriteMany claim {cname} is mounted writable by the Deployment's replicas")
        writers = [j for j in jobs for v in j["spec"]["template"]["spec"].get("volumes", [])
                   if (v.get("persistentVolumeClaim") or {}).get("claimName") == cname]
        pb.check(len(writers) == 1, f"{name}: ReadWriteMany claim {cname} needs exactly one writing Job, has {len(writers)}")
        pb.check(name.endswith("-shared"), f"{name}: a ReadWriteMany claim outside an opt-in (-shared) overlay")
    log_jobs = [j for j in jobs if (j["metadata"].get("labels") or {}).get("app.kubernetes.io/component") == "log-depth"]
    for j in log_jobs:
        check_log_job(pb, name, j, c, cms, svcs=by_kind.get("Service", []))
    for j in (j for j in jobs if j not in log_jobs):
        jspec = j["spec"]["template"]["spec"]
        jc = jspec["containers"][0]
        jenv = {e["name"]: e.get("value") for e in jc.get("env", [])}
        pb.check(jenv.get("BI3D_EXIT_AFTER_WARMUP") == "true", f"{name}: Job {j['metadata']['name']} must run with BI3D_EXIT_AFTER_WARMUP=true")
        pb.check(jc.get("image") == c["image"], f"{name}: Job {j['metadata']['name']} builds engines with {jc.get('image')}, the pods run {c['image']}")
        pb.check(any((ef.get("configMapRef") or {}).get("name") == ((c.get("envFrom") or [{}])[0].get("configMapRef") or {}).get("name")
                     for ef in jc.get("envFrom", [])), f"{name}: Job {j['metadata']['name']} must read the pods' ConfigMap")
        pb.check(str((jc.get("resources", {}).get("limits") or {}).get("nvidia.com/gpu")) == "1", f"{name}: Job {j['metadata']['name']} needs limits nvidia.com/gpu: 1")
        jsc = jspec.get("securityContext", {})
        pb.check(jsc.get("runAsNonRoot") is True and (jc.get("securityContext") or {}).get("readOnlyRootFilesystem") is True,
                 f"{name}: Job {j['metadata']['name']} must run as non-root with a read-only root filesystem")

    # Services: selectors, named ports.
    svcs = by_kind.get("Service", [])
    pb.check(bool(svcs), f"{name}: no Service")
    for s in svcs:
        sname = s["metadata"]["name"]
        pb.check(selects({"matchLabels": s["spec"].get("selector", {})}, pod_labels), f"{name}: Service {sname} does not select the pods")
        sports = {p["name"]: (p["port"], p.get("targetPort")) for p in s["spec"]["ports"]}
        pb.check(sports.get("http") == (8000, "http") and sports.get("grpc") == (8001, "grpc"), f"{name}: Service {sname} ports must be http 8000->http, grpc 8001->grpc, got {sports}")

    # ServiceMonitor: selects exactly the one ClusterIP Service, on a port it has.
    for sm in by_kind.get("ServiceMonitor", []):
        chosen = [s for s in svcs if selects(sm["spec"]["selector"], s["metadata"].get("labels", {}))]
        pb.check(len(chosen) == 1, f"{name}: ServiceMonitor selects {len(chosen)} Services ({[s['metadata']['name'] for s in chosen]}); want exactly one, or pods are scraped twice")
        for ep in sm["spec"]["endpoints"]:
            pb.check(ep.get("path") == "/metrics" and ep.get("port") == "http", f"{name}: ServiceMonitor endpoint must scrape /metrics on port http")
            for s in chosen:
                pb.check(ep.get("port") in {p["name"] for p in s["spec"]["ports"]}, f"{name}: ServiceMonitor port {ep.get('port')} not on Service {s['metadata']['name']}")
            if "interval" in ep and "scrapeTimeout" in ep:
                pb.check(seconds(ep["scrapeTimeout"]) <= seconds(ep["interval"]), f"{name}: scrapeTimeout exceeds interval")

    # PDB, NetworkPolicy, HPA.
    for pdb in by_kind.get("PodDisruptionBudget", []):
        pb.check(selects(pdb["spec"]["selector"], pod_labels), f"{name}: PodDisruptionBudget does not select the pods")
    for np_ in by_kind.get("NetworkPolicy", []):
        pb.check(selects(np_["spec"]["podSelector"], pod_labels), f"{name}: NetworkPolicy does not select the pods")
        pb.check(np_["spec"].get("policyTypes") == ["Ingress"], f"{name}: NetworkPolicy policyTypes must be [Ingress]")
        allowed = sorted((p.get("protocol", "TCP"), p["port"]) for rule in np_["spec"].get("ingress", []) for p in rule.get("ports", []))
        pb.check(allowed == [("TCP", 8000), ("TCP", 8001)], f"{name}: NetworkPolicy must allow exactly TCP 8000 and 8001, got {allowed}")
        pb.check(all(rule.get("ports") for rule in np_["spec"].get("ingress", [])), f"{name}: an ingress rule without ports allows every port")
    hpas = by_kind.get("HorizontalPodAutoscaler", [])
    pb.check(len(hpas) == 1, f"{name}: expected one HorizontalPodAutoscaler")
    for h in hpas:
        ref = h["spec"]["scaleTargetRef"]
        pb.check(ref.get("kind") == "Deployment" and ref.get("name") == dep["metadata"]["name"], f"{name}: HPA targets {ref}")
        pb.check(h["spec"].get("minReplicas", 1) <= h["spec"]["maxReplicas"], f"{name}: HPA minReplicas > maxReplicas")
        for m in h["spec"].get("metrics", []):
            if m["type"] == "Pods":
                pb.check(m["pods"]["metric"]["name"] in args.hpa_metric, f"{name}: HPA Pods metric {m['pods']['metric']['name']} is not served by the prometheus-adapter rules ({args.hpa_metric})")

    # Labels: every object carries the app's name label.
    for d in docs:
        pb.check((d["metadata"].get("labels") or {}).get("app.kubernetes.io/name") == "bi3d-serve",
                 f"{name}: {d['kind']}/{d['metadata']['name']} lacks app.kubernetes.io/name: bi3d-serve")

    return pb.finish(f"{name}: {len(docs)} objects consistent (provider {provider}, image {c['image']}, "
                     f"startup budget {budget}s, grace {tgps}s > {drain}+{grace}s)")


# ------------------------------------------------------------------------------------------------
# prometheus-adapter rules


def adapter_metric_names(path: Path) -> list[tuple[str, str]]:
    """(series the rule reads, custom metric name it serves) for each rule."""
    cm = yaml.safe_load(path.read_text())
    cfg = yaml.safe_load(cm["data"]["config.yaml"])
    out = []
    for r in cfg.get("rules", []):
        series = re.match(r"\s*([a-zA-Z_:][a-zA-Z0-9_:]*)", r["seriesQuery"]).group(1)
        name = series
        if "name" in r:
            name = re.sub(r["name"].get("matches", "^(.*)$"), r["name"].get("as", "$1").replace("$", "\\"), series)
        out.append((series, name))
    return out


def cmd_adapter(args) -> int:
    pb = Problems()
    path = Path(args.file)
    cm = yaml.safe_load(path.read_text())
    pb.check(cm.get("kind") == "ConfigMap" and "config.yaml" in (cm.get("data") or {}), f"{path}: must be a ConfigMap with data.config.yaml")
    cfg = yaml.safe_load(cm["data"]["config.yaml"])
    for i, r in enumerate(cfg.get("rules", [])):
        for key in ("seriesQuery", "resources", "metricsQuery"):
            pb.check(key in r, f"{path}: rules[{i}] lacks {key}")
        ov = (r.get("resources") or {}).get("overrides") or {}
        pb.check(ov.get("pod", {}).get("resource") == "pod" and ov.get("namespace", {}).get("resource") == "namespace",
                 f"{path}: rules[{i}] must map the namespace and pod labels to their resources")
        for tmpl in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
            pb.check(tmpl in r.get("metricsQuery", ""), f"{path}: rules[{i}].metricsQuery lacks {tmpl}")
    names = adapter_metric_names(path)
    pb.check(bool(names), f"{path}: no rules")
    allowed = {l.strip() for l in Path(args.allow).read_text().splitlines() if l.strip()}
    for series, _ in names:
        pb.check(series in allowed, f"{path}: rule reads {series}, which the server does not export")
    # stdout carries only the served metric names (check.sh passes them to `semantics`).
    for p in pb.items:
        print(f"  - {p}", file=sys.stderr)
    if pb.items:
        return 1
    print(" ".join(n for _, n in names))
    return 0


# ------------------------------------------------------------------------------------------------
# Metric names


def cmd_metric_names(args) -> int:
    pb = Problems()
    allowed = [l.strip() for l in Path(args.allow).read_text().splitlines() if l.strip()]
    pb.check(len(allowed) == len(set(allowed)), f"{args.allow}: duplicate names")
    for a in allowed:
        pb.check(METRIC_TOKEN.fullmatch(a) is not None, f"{args.allow}: {a!r} is not a bi3d_ metric name")
    used: dict[str, set[str]] = {}
    for f in args.files:
        for tok in METRIC_TOKEN.findall(Path(f).read_text()):
            base = tok if tok in allowed else HISTOGRAM_SUFFIX.sub("", tok)
            used.setdefault(base, set()).add(f)
    for name in sorted(set(used) - set(allowed)):
        pb.add(f"{name} is not an exported metric (used in {', '.join(sorted(used[name]))})")
    unused = sorted(set(allowed) - set(used))
    print(f"{len(args.files)} files use {len(set(used) & set(allowed))} of {len(allowed)} exported metrics"
          + (f"; not referenced anywhere: {', '.join(unused)}" if unused else ""))
    return pb.finish("every bi3d_* name is in deploy/metric-names.txt")


# ------------------------------------------------------------------------------------------------
# Grafana dashboard


def walk_panels(panels):
    for p in panels:
        yield p
        yield from walk_panels(p.get("panels", []))


GRAFANA_VARS = {
    "$__rate_interval": "5m", "$__interval": "1m", "$__range": "1h",
    "${__rate_interval}": "5m", "${__interval}": "1m", "${__range}": "1h",
}


def cmd_dashboard(args) -> int:
    pb = Problems()
    dash = json.loads(Path(args.file).read_text())
    ds_ref = {"type": "prometheus", "uid": "${DS_PROMETHEUS}"}
    variables = {v["name"]: v for v in dash.get("templating", {}).get("list", [])}
    pb.check(variables.get("DS_PROMETHEUS", {}).get("type") == "datasource" and variables["DS_PROMETHEUS"].get("query") == "prometheus",
             "templating must define DS_PROMETHEUS as a prometheus datasource variable")
    pb.check(bool(dash.get("uid")) and bool(dash.get("title")), "uid and title required")
    ids = []
    exprs = []
    for p in walk_panels(dash.get("panels", [])):
        ids.append(p.get("id"))
        pb.check("gridPos" in p, f"panel {p.get('title')!r} has no gridPos")
        if p.get("type") == "row":
            continue
        pb.check(p.get("datasource") == ds_ref, f"panel {p.get('title')!r}: datasource must be {ds_ref}")
        targets = p.get("targets", [])
        pb.check(bool(targets), f"panel {p.get('title')!r} has no queries")
        for t in targets:
            pb.check(t.get("datasource") == ds_ref, f"panel {p.get('title')!r} {t.get('refId')}: datasource must be {ds_ref}")
            pb.check(bool(t.get("expr")), f"panel {p.get('title')!r} {t.get('refId')}: empty expr")
            exprs.append((p.get("title"), t.get("refId"), t.get("expr", "")))
    for name, v in variables.items():
        if v.get("type") == "query":
            q = v.get("query")
            exprs.append((f"variable {name}", "query", q.get("query") if isinstance(q, dict) else q))
    pb.check(len(ids) == len(set(ids)), "duplicate panel ids")

    if args.promql_rules:
        # Every query as a recording rule, with Grafana's variables filled in, for `promtool check
        # rules` to parse. label_values() is Grafana syntax: check its inner series selector.
        rules = []
        for i, (title, ref, e) in enumerate(exprs):
            m = re.fullmatch(r"\s*label_values\((.*),\s*[a-zA-Z_]+\)\s*", e or "")
            if m:
                e = m.group(1)
            for k, v in GRAFANA_VARS.items():
                e = e.replace(k, v)
            e = re.sub(r"\$\{?[a-zA-Z_]+\}?", ".*", e)
            rules.append({"record": f"dashboard_query_{i}", "expr": e, "labels": {"panel": str(title)[:60], "ref": str(ref)}})
        Path(args.promql_rules).write_text(yaml.safe_dump({"groups": [{"name": "dashboard-queries", "rules": rules}]}, sort_keys=False))
    return pb.finish(f"{args.file}: {len(ids)} panels, {len(exprs)} queries, datasource ${{DS_PROMETHEUS}} throughout")


# ------------------------------------------------------------------------------------------------
# GPU image pins: what Dockerfile.cuda installs is what its comments and the READMEs say


def cmd_gpu_pins(args) -> int:
    pb = Problems()
    df = (DEPLOY / "docker" / "Dockerfile.cuda").read_text()
    docs = {"deploy/README.md": (DEPLOY / "README.md").read_text(), "README.md": (DEPLOY.parent / "README.md").read_text()}
    arg = lambda name: (re.search(rf"^ARG {name}=(\S+)$", df, re.M) or [None, None])[1]
    trt, image = arg("TENSORRT_VERSION"), arg("CUDA_IMAGE")
    pb.check(trt is not None and image is not None, "Dockerfile.cuda: ARG TENSORRT_VERSION and ARG CUDA_IMAGE must be pinned")
    if trt and image:
        cuda = re.search(r"nvidia/cuda:(\d+\.\d+)", image).group(1)
        # TensorRT built for the base image's CUDA minor version, for x86-64 (the comment says which)
        pb.check(trt.endswith(f"+cuda{cuda}"), f"TENSORRT_VERSION {trt} is not built for the base image's CUDA {cuda}")
        pb.check(re.search(rf"{re.escape(trt)} is the x86-64 build", df) is not None,
                 f"Dockerfile.cuda: the comment does not state that {trt} is the x86-64 build")
        for doc, text in docs.items():
            stated = set(re.findall(r"TENSORRT_VERSION=(\S+?)`", text))
            pb.check(stated <= {trt}, f"{doc} states TENSORRT_VERSION {sorted(stated)}, the Dockerfile pins {trt}")
        pb.check(f"TENSORRT_VERSION={trt}`" in docs["deploy/README.md"], f"deploy/README.md does not state TENSORRT_VERSION={trt}")
        m = re.search(r"cuDNN in this image: (\d+\.\d+\.\d+\.\d+)", df)
        if pb.check(m is not None, "Dockerfile.cuda: no comment stating the base image's cuDNN version"):
            for doc, text in docs.items():
                stated = set(re.findall(r"cuDNN (9\.\d+\.\d+\.\d+)", text))
                pb.check(stated <= {m.group(1)}, f"{doc} states cuDNN {sorted(stated)}, the Dockerfile says {m.group(1)}")
            pb.check(f"cuDNN {m.group(1)}" in docs["deploy/README.md"], f"deploy/README.md does not state cuDNN {m.group(1)}")
        for doc, text in docs.items():
            for tag in set(re.findall(r"nvidia/cuda:[\w.-]+", text)):
                pb.check(tag == image, f"{doc} names the base image {tag}, the Dockerfile uses {image}")
    return pb.finish(f"Dockerfile.cuda pins TensorRT {trt} on {image}; the READMEs say the same")


# ------------------------------------------------------------------------------------------------
# Alert rules without promtool

DURATION = re.compile(r"^([0-9]+(ms|s|m|h|d|w|y))+$")


def cmd_rules_structure(args) -> int:
    pb = Problems()
    doc = yaml.safe_load(Path(args.file).read_text())
    groups = doc.get("groups") if isinstance(doc, dict) else None
    if not pb.check(isinstance(groups, list) and groups, f"{args.file}: top level must be `groups:` with at least one group"):
        return pb.finish("")
    pb.check(set(doc) == {"groups"}, f"{args.file}: unexpected top-level keys {sorted(set(doc) - {'groups'})}")
    names, count = set(), 0
    for g in groups:
        gname = g.get("name")
        pb.check(isinstance(gname, str) and gname and gname not in names, f"group name {gname!r} missing or duplicated")
        names.add(gname)
        pb.check(set(g) <= {"name", "interval", "rules", "limit", "query_offset", "labels"}, f"group {gname}: unexpected keys {sorted(set(g))}")
        if "interval" in g:
            pb.check(DURATION.match(str(g["interval"])) is not None, f"group {gname}: bad interval {g['interval']}")
        alerts = set()
        for r in g.get("rules", []):
            count += 1
            kind = [k for k in ("alert", "record") if k in r]
            pb.check(len(kind) == 1, f"group {gname}: a rule needs exactly one of alert/record: {r}")
            ident = r.get("alert") or r.get("record")
            pb.check(isinstance(r.get("expr"), str) and r["expr"].strip() != "", f"{ident}: empty expr")
            expr = r.get("expr", "")
            pb.check(expr.count("(") == expr.count(")") and expr.count("{") == expr.count("}") and expr.count("[") == expr.count("]"),
                     f"{ident}: unbalanced brackets in expr")
            allowed_keys = {"alert", "expr", "for", "keep_firing_for", "labels", "annotations"} if "alert" in r else {"record", "expr", "labels"}
            pb.check(set(r) <= allowed_keys, f"{ident}: unexpected keys {sorted(set(r) - allowed_keys)}")
            for k in ("for", "keep_firing_for"):
                if k in r:
                    pb.check(DURATION.match(str(r[k])) is not None, f"{ident}: bad {k} {r[k]!r}")
            for k in ("labels", "annotations"):
                if k in r:
                    pb.check(isinstance(r[k], dict) and all(isinstance(v, str) for v in r[k].values()), f"{ident}: {k} must map to strings")
            if "alert" in r:
                pb.check(re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", r["alert"]) is not None, f"{ident}: invalid alert name")
                pb.check(r["alert"] not in alerts, f"{ident}: duplicated in group {gname}")
                alerts.add(r["alert"])
                pb.check("severity" in (r.get("labels") or {}), f"{ident}: no severity label")
                pb.check("summary" in (r.get("annotations") or {}), f"{ident}: no summary annotation")
    return pb.finish(f"{args.file}: {len(groups)} group(s), {count} rules structurally valid (PromQL not parsed without promtool)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("dockerfiles").set_defaults(fn=cmd_dockerfiles)
    sub.add_parser("kustomize-refs").set_defaults(fn=cmd_kustomize_refs)
    sub.add_parser("gpu-pins").set_defaults(fn=cmd_gpu_pins)
    p = sub.add_parser("split")
    p.add_argument("rendered")
    p.add_argument("standard")
    p.add_argument("crds")
    p.set_defaults(fn=cmd_split)
    p = sub.add_parser("semantics")
    p.add_argument("name")
    p.add_argument("rendered")
    p.add_argument("--hpa-metric", nargs="+", required=True)
    p.set_defaults(fn=cmd_semantics)
    p = sub.add_parser("adapter")
    p.add_argument("file")
    p.add_argument("--allow", default=str(DEPLOY / "metric-names.txt"))
    p.set_defaults(fn=cmd_adapter)
    p = sub.add_parser("metric-names")
    p.add_argument("allow")
    p.add_argument("files", nargs="+")
    p.set_defaults(fn=cmd_metric_names)
    p = sub.add_parser("dashboard")
    p.add_argument("file")
    p.add_argument("--promql-rules")
    p.set_defaults(fn=cmd_dashboard)
    p = sub.add_parser("rules-structure")
    p.add_argument("file")
    p.set_defaults(fn=cmd_rules_structure)
    args = ap.parse_args()
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
