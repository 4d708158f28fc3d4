#!/usr/bin/env bash
# Builds the service image from the Dockerfile with whatever engine is here (docker, podman, buildah),
# runs it as deploy/k8s does (uid 10001, read-only root filesystem, /tmp and the state dir writable),
# checks /readyz, /v1/model and one /v1/detect on a simulated frame, and stops it. Run before each release.
#
# usage: scripts/build_image.sh [--engine docker|podman|buildah] [--tag TAG] [--base IMAGE]
#                               [--debian-base] [--port PORT] [--keep-image]
#   --engine       default: docker when its daemon answers, else podman, else buildah (CALIDET_ENGINE)
#   --tag          the image's name (default calidet:<version in pyproject.toml>)
#   --base         the Dockerfile's BASE (default python:3.11-slim)
#   --debian-base  make a Debian bookworm base with mmdebstrap (python3, venv) and build on it, for a
#                  machine that cannot pull python:3.11-slim; chosen by itself when the pull fails and
#                  mmdebstrap is present. The host's CA bundle goes into it, so that pip in the build
#                  trusts what the host trusts (a TLS-intercepting proxy).
#   --port         the host port the container is published on (default: a free one)
#   --keep-image   keep the image afterwards (default: kept; --remove-image removes it)
# podman / buildah: STORAGE_DRIVER and BUILDAH_ISOLATION are honoured (chroot isolation by default here,
# which also builds inside a container). When `podman run` cannot start a container (no rlimits or
# namespaces in a sandbox) and buildah is present, the check runs the image's root filesystem itself
# (buildah mount), read-only in a private mount namespace with tmpfs /tmp and state dir, as uid 10001 on
# the host network (as root; otherwise `buildah run --isolation chroot`, root filesystem writable).
set -euo pipefail
cd "$(dirname "$0")/.."

ENGINE="${CALIDET_ENGINE:-}"
VERSION="$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml | head -1)"
TAG="calidet:${VERSION}"
BASE="python:3.11-slim"
DEBIAN_BASE=0
PORT=""
REMOVE_IMAGE=0
TOKEN="build-image-check"

while [ $# -gt 0 ]; do
    case "$1" in
        --engine) ENGINE="$2"; shift 2 ;;
        --tag) TAG="$2"; shift 2 ;;
        --base) BASE="$2"; shift 2 ;;
        --debian-base) DEBIAN_BASE=1; shift ;;
        --port) PORT="$2"; shift 2 ;;
        --keep-image) REMOVE_IMAGE=0; shift ;;
        --remove-image) REMOVE_IMAGE=1; shift ;;
        -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build_image.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

say() { printf '[build_image] %s\n' "$*"; }
die() { printf '[build_image] FAILED: %s\n' "$*" >&2; exit 1; }

if [ -z "$ENGINE" ]; then
    if command -v docker >/dev/null && docker info >/dev/null 2>&1; then ENGINE=docker
    elif command -v podman >/dev/null; then ENGINE=podman
    elif command -v buildah >/dev/null; then ENGINE=buildah
    else die "no container engine: install docker, podman or buildah (apt-get install buildah podman runc)"
    fi
fi
case "$ENGINE" in docker|podman|buildah) ;; *) die "unknown engine $ENGINE" ;; esac
command -v "$ENGINE" >/dev/null || die "$ENGINE is not installed"
command -v python3 >/dev/null || die "python3 is needed on the host for the checks"
if [ "$ENGINE" != docker ]; then
    export BUILDAH_ISOLATION="${BUILDAH_ISOLATION:-chroot}"
fi
say "engine: $ENGINE ($("$ENGINE" --version 2>/dev/null | head -1))"

# -- the base image ---------------------------------------------------------------------------------------
image_exists() {
    case "$ENGINE" in
        docker|podman) "$ENGINE" image inspect "$1" >/dev/null 2>&1 ;;
        buildah) buildah inspect --type image "$1" >/dev/null 2>&1 ;;
    esac
}

make_debian_base() {
    command -v mmdebstrap >/dev/null || die "--debian-base needs mmdebstrap (apt-get install mmdebstrap)"
    local tar name="localhost/calidet-base:bookworm"
    if image_exists "$name"; then BASE="$name"; say "base: $name (already built)"; return; fi
    tar="$(mktemp -d)/base.tar"
    say "base: making $name with mmdebstrap (Debian bookworm, python3 3.11, venv)"
    mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,python-is-python3,ca-certificates \
        bookworm "$tar"
    local cert=/etc/ssl/certs/ca-certificates.crt
    case "$ENGINE" in
        docker|podman)
            "$ENGINE" import --change "ENV PIP_CERT=$cert" --change "ENV SSL_CERT_FILE=$cert" \
                --change "ENV LANG=C.UTF-8" "$tar" "$name" >/dev/null
            if [ -f "$cert" ]; then  # the host's bundle: what the host's own pip trusts
                local ctr; ctr="$("$ENGINE" create "$name" true)"
                "$ENGINE" cp "$cert" "$ctr:$cert" && "$ENGINE" commit "$ctr" "$name" >/dev/null
                "$ENGINE" rm "$ctr" >/dev/null
            fi ;;
        buildah)
            local ctr; ctr="$(buildah from scratch)"
            buildah add --quiet "$ctr" "$tar" / >/dev/null
            [ -f "$cert" ] && buildah copy --quiet "$ctr" "$cert" "$cert" >/dev/null
            buildah config --env PIP_CERT="$cert" --env SSL_CERT_FILE="$cert" --env LANG=C.UTF-8 "$ctr"
            buildah commit --quiet "$ctr" "$name" >/dev/null
            buildah rm "$ctr" >/dev/null ;;
    esac
    rm -rf "$(dirname "$tar")"
    BASE="$name"
}

if [ "$DEBIAN_BASE" = 1 ]; then
    make_debian_base
elif ! image_exists "$BASE"; then
    say "base: pulling $BASE"
    if ! "$ENGINE" pull "$BASE" >/dev/null 2>&1; then
        command -v mmdebstrap >/dev/null || die "cannot pull $BASE (and no mmdebstrap for --debian-base)"
        say "base: $BASE cannot be pulled here"
        make_debian_base
    fi
fi

# -- build ------------------------------------------------------------------------------------------------
say "build: $TAG from Dockerfile on $BASE"
t0=$(date +%s)
build_log="$(mktemp)"
case "$ENGINE" in
    docker) build=(docker build) ;;
    podman) build=(podman build --format docker) ;;
    buildah) build=(buildah bud --format docker) ;;
esac
if ! "${build[@]}" --build-arg "BASE=$BASE" -t "$TAG" -f Dockerfile . >"$build_log" 2>&1; then
    tail -40 "$build_log" >&2
    die "the build failed (log above)"
fi
rm -f "$build_log"
case "$ENGINE" in
    docker|podman) size=$("$ENGINE" image inspect --format '{{.Size}}' "$TAG") ;;
    buildah) size=$(buildah inspect --type image --format '{{.ImageSize}}' "$TAG" 2>/dev/null || echo 0) ;;
esac
say "build: done in $(( $(date +%s) - t0 )) s, $(( size / 1000000 )) MB"

# -- run --------------------------------------------------------------------------------------------------
if [ -z "$PORT" ]; then
    PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
fi
URL="http://127.0.0.1:$PORT"
NAME="calidet-check-$$"
RUNNER=""
BUILDAH_CTR=""
BUILDAH_PID=""
ROOTFS=""
WORK="$(mktemp -d)"

cleanup() {
    case "$RUNNER" in
        docker|podman) "$RUNNER" rm -f "$NAME" >/dev/null 2>&1 || true ;;
        buildah|chroot)
            if [ -n "$BUILDAH_PID" ]; then
                kill -TERM -- "-$BUILDAH_PID" 2>/dev/null || true
                wait "$BUILDAH_PID" 2>/dev/null || true
            fi
            [ -n "$ROOTFS" ] && buildah umount "$BUILDAH_CTR" >/dev/null 2>&1 || true
            [ -n "$BUILDAH_CTR" ] && buildah rm "$BUILDAH_CTR" >/dev/null 2>&1 || true ;;
    esac
    rm -rf "$WORK"
    if [ "$REMOVE_IMAGE" = 1 ]; then
        case "$ENGINE" in
            docker|podman) "$ENGINE" rmi "$TAG" >/dev/null 2>&1 || true ;;
            buildah) buildah rmi "$TAG" >/dev/null 2>&1 || true ;;
        esac
    fi
}
trap cleanup EXIT

# as deploy/k8s/deployment.yaml: read-only root, uid 10001, /tmp and the state dir writable
run_engine() {
    "$1" run -d --name "$NAME" -p "127.0.0.1:$PORT:8000" --read-only --user 10001:10001 \
        --mount type=tmpfs,destination=/tmp,tmpfs-mode=1777 \
        --mount type=tmpfs,destination=/var/lib/calidet,tmpfs-mode=1777 \
        -e CALIDET_ADMIN_TOKEN="$TOKEN" -e CALIDET_WORKERS=2 -e CALIDET_THREADS=1 \
        -e MPLCONFIGDIR=/tmp/matplotlib "$TAG" >/dev/null
}

# the image's ENV lines, for the chroot runner (PATH first: the image's own, when it has one, wins)
IMAGE_ENV=(PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin)

in_image() {  # a command in the running container, its stdout here
    case "$RUNNER" in
        docker|podman) "$RUNNER" exec "$NAME" "$@" ;;
        chroot) env -i "${IMAGE_ENV[@]}" chroot --userspec=10001:10001 "$ROOTFS" sh -c 'cd /app && exec "$@"' sh "$@" ;;
        buildah) buildah run --isolation chroot --user 10001:10001 "$BUILDAH_CTR" -- "$@" ;;
    esac
}

if [ "$ENGINE" = docker ]; then
    run_engine docker || die "docker run failed"
    RUNNER=docker
elif command -v podman >/dev/null && run_engine podman 2>"$WORK/podman.err"; then
    RUNNER=podman
else
    [ -s "$WORK/podman.err" ] && say "run: podman cannot start a container here: $(tail -1 "$WORK/podman.err")"
    podman rm -f "$NAME" >/dev/null 2>&1 || true
    command -v buildah >/dev/null || die "no engine can run the image"
    BUILDAH_CTR="$(buildah from "$TAG")"
    if [ "$(id -u)" = 0 ] && command -v unshare >/dev/null && command -v chroot >/dev/null; then
        # the image's root filesystem mounted read-only in a private mount namespace, tmpfs on /tmp and
        # the state dir, the service run in it as uid 10001: what the Deployment's securityContext does
        say "run: the image's root read-only in a mount namespace (buildah mount, unshare, chroot; host network)"
        ROOTFS="$(buildah mount "$BUILDAH_CTR")"
        mapfile -t -O 1 IMAGE_ENV < <(buildah inspect --type image --format '{{range .OCIv1.Config.Env}}{{println .}}{{end}}' "$TAG" | sed '/^$/d')
        cat >"$WORK/chroot.sh" <<SH
set -e
mount --bind "$ROOTFS" "$ROOTFS"
mount -o remount,bind,ro "$ROOTFS"
mount -t tmpfs -o mode=1777 tmpfs "$ROOTFS/tmp"
mount -t tmpfs -o mode=1777 tmpfs "$ROOTFS/var/lib/calidet"
mount -t proc proc "$ROOTFS/proc"
mount --rbind /dev "$ROOTFS/dev"
if touch "$ROOTFS/app/.write-check" 2>/dev/null; then echo "the root filesystem is writable"; exit 1; fi
exec chroot --userspec=10001:10001 "$ROOTFS" sh -c 'cd /app && exec .venv-serve/bin/calidet serve --host 127.0.0.1 --port $PORT'
SH
        setsid env -i "${IMAGE_ENV[@]}" CALIDET_ADMIN_TOKEN="$TOKEN" CALIDET_WORKERS=2 CALIDET_THREADS=1 \
            MPLCONFIGDIR=/tmp/matplotlib "$(command -v unshare)" -m bash "$WORK/chroot.sh" >"$WORK/server.log" 2>&1 &
        BUILDAH_PID=$!
        RUNNER=chroot
    else
        say "run: buildah run --isolation chroot (host network, root filesystem writable)"
        setsid buildah run --isolation chroot --user 10001:10001 \
            --env CALIDET_ADMIN_TOKEN="$TOKEN" --env CALIDET_WORKERS=2 --env CALIDET_THREADS=1 \
            "$BUILDAH_CTR" -- .venv-serve/bin/calidet serve --host 127.0.0.1 --port "$PORT" \
            >"$WORK/server.log" 2>&1 &
        BUILDAH_PID=$!
        RUNNER=buildah
    fi
fi
say "run: $RUNNER, $URL, uid $(in_image id -u)"

# -- checks -----------------------------------------------------------------------------------------------
t0=$(date +%s)
until python3 - "$URL/readyz" <<'EOF' 2>/dev/null
import sys, urllib.request
sys.exit(urllib.request.urlopen(sys.argv[1], timeout=2).status != 200)
EOF
do
    if [ -n "$BUILDAH_PID" ] && ! kill -0 "$BUILDAH_PID" 2>/dev/null; then
        tail -30 "$WORK/server.log" >&2
        die "the service exited before it was ready (log above)"
    fi
    if [ -z "$BUILDAH_PID" ] && [ "$("$RUNNER" inspect --format '{{.State.Running}}' "$NAME")" != true ]; then
        "$RUNNER" logs "$NAME" 2>&1 | tail -30 >&2
        die "the container exited before it was ready (log above)"
    fi
    if [ $(( $(date +%s) - t0 )) -gt 120 ]; then
        case "$RUNNER" in
            docker|podman) "$RUNNER" logs "$NAME" 2>&1 | tail -30 >&2 ;;
            buildah|chroot) tail -30 "$WORK/server.log" >&2 ;;
        esac
        die "/readyz did not answer 200 within 120 s"
    fi
    sleep 1
done
say "readyz: 200 after $(( $(date +%s) - t0 )) s"

# a simulated KITTI frame, made by the image's own simulator (no host dependencies)
in_image .venv-serve/bin/python -c "
import sys
from detector.sim.generate import simulate_frame
sys.stdout.buffer.write(simulate_frame('kitti64', 123, 0).scan.points.astype('<f4').tobytes())
" >"$WORK/frame.bin"

python3 - "$URL" "$WORK/frame.bin" <<'EOF'
import json
import sys
import time
import urllib.request

url, frame = sys.argv[1], open(sys.argv[2], "rb").read()


def get(path: str) -> dict:
    with urllib.request.urlopen(url + path, timeout=10) as r:
        return json.loads(r.read())


ready = get("/readyz")
print(f"[build_image] readyz: model {ready['model_sha256'][:12]}, calibration version {ready['calibration_version']}")
providers = get("/v1/model").get("execution_providers", {}).get("in_use")
print(f"[build_image] model: execution providers {providers}")
req = urllib.request.Request(
    url + "/v1/detect?format=kitti&score_threshold=0.3",
    data=frame,
    headers={"Content-Type": "application/octet-stream"},
    method="POST",
)
t0 = time.perf_counter()
with urllib.request.urlopen(req, timeout=60) as r:
    status, body = r.status, json.loads(r.read())
ms = (time.perf_counter() - t0) * 1e3
dets = body["frames"][0]["detections"]
if status != 200 or not dets or body["model"]["sha256"] != ready["model_sha256"]:
    sys.exit(f"[build_image] FAILED: /v1/detect answered {status} with {len(dets)} detections")
best = max(d["score"] for d in dets)
print(f"[build_image] detect: 200, {len(frame) // 16} points, {len(dets)} cars (best score {best:.2f}), {ms:.0f} ms")
EOF
say "ok: $TAG builds, runs as uid 10001 and serves detections"
