#!/usr/bin/env python3
"""Proves the runtime image's contents without a Docker engine.

Builds the root file system the Dockerfile's runtime stage describes: a Debian bookworm minbase
root (debootstrap, the release of `FROM debian:bookworm-slim`), then the stage's own RUN, WORKDIR,
COPY, USER and ENV lines applied as Docker would (COPY --from=build takes the binary this machine
builds with the same toolchain). Then, in a mount namespace with that root bind-mounted read-only
and the daemon running as the image's user:

- the root holds no compiler and no Python;
- without a token the daemon exits at once, saying how to pass one;
- with a token it serves 0.0.0.0:8080, the HEALTHCHECK command passes, a POST of 3.2 s of one
  vehicle is accepted and GET /v1/predictions has its prediction;
- the user cannot write anywhere in the root;
- the same again as deploy/docker-compose.yml runs it: its environment, the example tokens file (with
  secrets put in) mounted read-only at /run/secrets as its Docker secret, and /metrics answering the
  Prometheus token at Host deeptrack:8080, the name the compose file's Prometheus scrapes.

Run as root (debootstrap, which it installs when missing, chroot, mount namespaces):
    sudo scripts/image-root.py
Traffic goes to 127.0.0.1 only. Each check prints one line; the script exits 1 at the first failure.
"""

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CACHE = Path(os.environ.get("IMAGE_ROOT_CACHE", "/var/tmp/deeptrack-image-root"))
SECRET = "image-root-check-secret-0123456789"


def ok(what):
    print(f"ok   {what}", flush=True)


def fail(what):
    print(f"FAIL {what}", flush=True)
    sys.exit(1)


def runtime_stage(dockerfile):
    """The instructions after the last FROM, continuation lines joined, comments dropped."""
    lines, cur = [], ""
    for raw in dockerfile.read_text().splitlines():
        if raw.lstrip().startswith("#"):
            continue
        cur += raw.rstrip("\\").strip() + " "
        if not raw.endswith("\\"):
            if cur.strip():
                lines.append(cur.strip())
            cur = ""
    last = max(i for i, line in enumerate(lines) if line.upper().startswith("FROM "))
    return lines[last], lines[last + 1:]


def base_root():
    """A bookworm minbase root, unpacked from a cached debootstrap tarball."""
    tarball = CACHE / "bookworm-minbase.tgz"
    if not tarball.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix="debootstrap-"))
        subprocess.run(["debootstrap", "--variant=minbase", f"--make-tarball={tarball}", "bookworm",
                        str(work / "r"), "http://deb.debian.org/debian"], check=True,
                       stdout=subprocess.DEVNULL)
        shutil.rmtree(work)
    root = Path(tempfile.mkdtemp(prefix="deeptrack-image-"))
    root.chmod(0o755)  # mkdtemp makes it 0700: the image's user must reach /usr/bin
    subprocess.run(["debootstrap", "--variant=minbase", f"--unpack-tarball={tarball}", "bookworm",
                    str(root), "http://deb.debian.org/debian"], check=True, stdout=subprocess.DEVNULL)
    return root


def apply(root, steps):
    """Applies the runtime stage to `root`; returns (user, env, healthcheck argv, entrypoint argv)."""
    workdir, user, env, health, entry, cmd = "/", "root", {}, None, [], []
    for step in steps:
        op, _, rest = step.partition(" ")
        op = op.upper()
        if op == "RUN":
            subprocess.run(["chroot", str(root), "sh", "-c", rest], check=True)
        elif op == "WORKDIR":
            workdir = rest
            (root / workdir.lstrip("/")).mkdir(parents=True, exist_ok=True)
        elif op == "COPY":
            args = shlex.split(rest)
            src_root = REPO
            if args[0].startswith("--from="):
                # the build stage's /src is this checkout; its target/release is our release build
                src_root = Path("/")
                args = [a.replace("/src/", str(REPO) + "/", 1) for a in args[1:]]
            *srcs, dest = args
            dest_path = root / (dest if dest.startswith("/") else f"{workdir}/{dest}").lstrip("/")
            files = [p for s in srcs for p in sorted((src_root).glob(s.lstrip("/")))]
            if not files:
                fail(f"COPY {rest}: nothing matches")
            for f in files:
                target = dest_path / f.name if dest.endswith("/") else dest_path
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, target)
        elif op == "USER":
            user = rest
        elif op == "ENV":
            k, _, v = rest.partition("=")
            env[k] = v
        elif op == "HEALTHCHECK":
            health = json.loads(rest[rest.index("CMD") + 3:].strip())
        elif op == "ENTRYPOINT":
            entry = json.loads(rest)
        elif op == "CMD":
            cmd = json.loads(rest)
        elif op in ("EXPOSE", "ARG", "LABEL"):
            pass
        else:
            fail(f"unknown instruction {op}")
    return user, workdir, env, health, entry + cmd


def uid_of(root, user):
    for line in (root / "etc/passwd").read_text().splitlines():
        name, _, uid, gid, *_ = line.split(":")
        if name == user:
            return int(uid), int(gid)
    fail(f"user {user} not in the root's /etc/passwd")


def in_root(root, uid, gid, workdir, env, argv, mounts=(), **kw):
    """Runs argv as the image's user in `root`, mounted read-only in a mount namespace of its own;
    `mounts`: (file outside, path inside) pairs bind-mounted read-only, as Docker mounts a secret."""
    binds = "".join(f"mount --bind {shlex.quote(str(src))} {root}{dst} && mount -o remount,bind,ro {root}{dst} && "
                    for src, dst in mounts)  # fmt: skip
    script = (
        f"mount --bind {root} {root} && mount -o remount,bind,ro {root} {root} && {binds}"
        f"mount -t proc proc {root}/proc && "
        f"exec chroot --userspec={uid}:{gid} {root} /usr/bin/env -i HOME={workdir} "
        + " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())
        + f" sh -c {shlex.quote('cd ' + workdir + ' && exec ' + shlex.join(argv))}"
    )
    return subprocess.Popen(["unshare", "-m", "--propagation", "private", "sh", "-c", script], **kw)


def http(method, path, body=None, token=SECRET, host=None):
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    if host:
        headers["Host"] = host
    req = urllib.request.Request(f"http://127.0.0.1:8080{path}", method=method,
                                 data=json.dumps(body).encode() if body is not None else None, headers=headers)
    with urllib.request.urlopen(req, timeout=5) as r:
        text = r.read()
        return r.status, (json.loads(text) if r.headers.get_content_type() == "application/json" else text.decode())


def compose_service():
    """deploy/docker-compose.yml's deeptrack service and the files of its secrets."""
    try:
        import yaml
    except ImportError:  # Debian's python3-yaml
        subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "python3-yaml"], check=True,
                       env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"}, stdout=subprocess.DEVNULL)
        import yaml
    doc = yaml.safe_load((REPO / "deploy/docker-compose.yml").read_text())
    svc = doc["services"]["deeptrack"]
    return svc, {name: doc["secrets"][name]["file"] for name in svc.get("secrets", [])}


def main():
    if os.geteuid() != 0:
        fail("run as root (debootstrap, chroot, mount namespaces)")
    if shutil.which("debootstrap") is None:
        subprocess.run(["apt-get", "update", "-qq"], check=True)
        subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", "debootstrap"], check=True,
                       env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"}, stdout=subprocess.DEVNULL)
    subprocess.run(["bash", "scripts/setup-rust.sh"], cwd=REPO, check=True)
    subprocess.run(["cargo", "build", "--release", "--locked", "--bin", "deeptrack"], cwd=REPO, check=True)
    base, steps = runtime_stage(REPO / "Dockerfile")
    if base != "FROM debian:bookworm-slim":
        fail(f"the runtime stage is {base!r}; this script builds bookworm roots")
    root = base_root()
    try:
        check(root, steps)
    finally:
        subprocess.run(["rm", "-rf", "--one-file-system", str(root)], check=False)


def check(root, steps):
    user, workdir, env, health, argv = apply(root, steps)
    ok(f"runtime root built from the Dockerfile's {len(steps)} runtime instructions ({root})")
    found = [t for t in ("cc", "gcc", "clang", "rustc", "cargo", "python", "python3")
             if any((root / d / t).exists() for d in ("usr/bin", "usr/local/bin", "bin"))]
    if found:
        fail(f"the root holds {found}")
    ok("no compiler and no Python in the root")
    uid, gid = uid_of(root, user)
    if uid == 0:
        fail("the image runs as root")
    ok(f"runs as {user} (uid {uid})")

    p = in_root(root, uid, gid, workdir, env, argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = p.communicate(timeout=20)
    if p.returncode == 0 or "DEEPTRACK_AUTH_TOKENS" not in out:
        fail(f"without tokens: exit {p.returncode}, {out!r}")
    ok(f"without a token it exits {p.returncode} at once: {out.splitlines()[0][:90]}...")

    one = {**env, "DEEPTRACK_AUTH_TOKENS": f"roadside:ingest+clock+read:{SECRET}"}
    daemon = in_root(root, uid, gid, workdir, one, argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        serve_checks(root, uid, gid, workdir, one, health, "the one-line docker run", "roadside", SECRET, SECRET)
    finally:
        daemon.terminate()
        daemon.wait(timeout=10)
    compose_checks(root, uid, gid, workdir, env, health, argv)


def compose_checks(root, uid, gid, workdir, env, health, argv):
    """The compose file's way: its environment, and the tokens file mounted as a Docker secret (the
    example file with real secrets in it); Prometheus scrapes with Host deeptrack:8080."""
    svc, secrets = compose_service()
    if svc.get("read_only") is not True:
        fail("the compose file does not run the daemon read-only")
    env = {**env, **{k: str(v) for k, v in svc.get("environment", {}).items()}}
    tokens = []

    def secret(_):
        tokens.append(f"compose-check-secret-{len(tokens)}-0123456789abcdef")
        return tokens[-1]

    text = re.sub(r"REPLACE-with-[A-Za-z0-9-]+", secret, (REPO / "deploy/tokens.example.toml").read_text())
    outside = Path(tempfile.mkdtemp(prefix="deeptrack-secret-"))
    outside.chmod(0o755)
    mounts = []
    for name in secrets:
        (outside / name).write_text(text)
        (outside / name).chmod(0o644)
        (root / "run/secrets").mkdir(parents=True, exist_ok=True)
        (root / "run/secrets" / name).touch()
        mounts.append((outside / name, f"/run/secrets/{name}"))
    if env.get("DEEPTRACK_AUTH_TOKENS_FILE") not in [m[1] for m in mounts]:
        fail(f"DEEPTRACK_AUTH_TOKENS_FILE {env.get('DEEPTRACK_AUTH_TOKENS_FILE')!r} is not a mounted secret")
    ingest, read, metrics = tokens[0], tokens[1], tokens[2]  # radar-north, tmc, prometheus in the example
    daemon = in_root(root, uid, gid, workdir, env, argv, mounts=mounts,
                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        serve_checks(root, uid, gid, workdir, env, health, "the compose service", "radar-north", ingest, read,
                     mounts)  # fmt: skip
        status, body = http("GET", "/metrics", token=metrics, host="deeptrack:8080")
        if status != 200 or "deeptrack_ready 1" not in body:
            fail(f"GET /metrics as Prometheus scrapes it (Host deeptrack:8080): {status}")
        ok("compose: /metrics answers the prometheus token at Host deeptrack:8080, deeptrack_ready 1")
    finally:
        daemon.terminate()
        daemon.wait(timeout=10)
        shutil.rmtree(outside)


def serve_checks(root, uid, gid, workdir, env, health, how, source, ingest, read, mounts=()):
    t0 = time.time()
    while True:
        probe = in_root(root, uid, gid, workdir, env, health, mounts=mounts, stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL)  # fmt: skip
        if probe.wait(timeout=10) == 0:
            break
        if time.time() - t0 > 60:
            fail(f"{how}: the HEALTHCHECK command never passed")
        time.sleep(0.5)
    ok(f"{how}: HEALTHCHECK passes after {time.time() - t0:.1f} s, on 0.0.0.0:8080 with its tokens")
    updates = [{"id": 7, "t": round(k * 0.1, 1), "x": 5.5, "y": 100.0 + 2.5 * k, "lane": 2} for k in range(40)]
    status, ack = http("POST", "/v1/tracks", updates, token=ingest)
    if status != 200 or ack["accepted"] != 40:
        fail(f"{how}: POST /v1/tracks: {status} {ack}")
    ok(f"{how}: POST /v1/tracks: 40 updates accepted")
    for _ in range(50):
        _, tick = http("GET", "/v1/predictions", token=read)
        if tick["predictions"]:
            break
        time.sleep(0.1)
    ids = [p["id"] for p in tick["predictions"]]
    if ids != [f"{source}/7"] or len(tick["predictions"][0]["points"]) != 25:
        fail(f"{how}: GET /v1/predictions: {tick}")
    ok(f"{how}: GET /v1/predictions: {source}/7 predicted 5 s ahead at tick {tick['tick']}")
    w = in_root(root, uid, gid, workdir, env, ["sh", "-c", "touch /app/x || touch /tmp/x || touch /x"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if w.wait(timeout=10) == 0:
        fail("the image's user could write to the root")
    ok("read-only root: the user writes nowhere, and the daemon needed no write")


if __name__ == "__main__":
    main()
