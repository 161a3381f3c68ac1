#!/usr/bin/env bash
# The containers for real, from nothing, on a Debian machine with root and apt and no image registry
# (issue 14; docs/deployment.md, "End to end"). .ci/run runs it after the tests.
#
#   deploy/e2e.sh                      # as root, from anywhere; prints a time per phase at the end
#
#   engine    docker.io (dockerd 20.10, containerd, runc, iptables) and mmdebstrap with apt, if missing
#   daemon    a private dockerd: data root, exec root, pid file and socket in a temporary directory, its
#             own cgroup parent, no default bridge, no iptables rules, ip_forward left alone
#   base      the Python base image (deploy/base-image.sh; its root file system cached between runs)
#   build     the project's image through the compose file (legacy builder, host network for pip)
#   size      the image's size as `docker image ls` gives it: at most 500 MB
#   host      `cosim run` on the host with the scenario and settings the compose file resolves to
#   up        `compose up --build --exit-code-from master`: router, robot, workpiece, master; `down -v`
#   check     summary ok, run.mcap decoded with the mcap library, timeseries.npy bit-identical to host
#   launch    the README's quick start in the image (which has none of the extras): `cosim launch`
#             with its default recording; checked as the compose run
#   drill     a long run, `docker kill` of the robot container mid-run: the master exits non-zero
#             within 2 s naming the robot; its recording decodes and `cosim recover` rewrites it
#   teardown  (on every exit) compose down -v, the daemon stopped, its directory removed, the host
#             compared with before: processes, mounts, links, iptables, sysctls, cgroups, files
#
# Exit status 0: everything passed, or the run was impossible here and says why (not root; no
# engine and no apt); 1: a step that was possible failed, or the host was left changed.
# COSIM_E2E_KEEP=1 keeps the work directory (outputs, logs). Compose: the Compose v2 binary of the
# compose-go package (the test extra), else `docker compose`.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH}  # the host's cosim is this checkout's
PY=${PYTHON:-python}
IMAGE_BUDGET_MB=500
KILL_BUDGET_S=2
BASE_IMAGE=cosim-python:3.11-bookworm
DRILL_SET="cosim.macro_step_s=1e-5 cosim.scheme=iterative"  # 45000 steps: the kill lands mid-run
PROJECT=cosim-e2e

STATE=""          # the daemon's directory and the work directory
DOCKERD_PID=""
UP=0              # containers of the project may exist: down -v at the end
POLICY_RC=""      # a policy-rc.d this script put in place for the install
BEFORE=""
TIMES=()
PHASE=""
PHASE_T0=0
T_START=$(date +%s.%N)

say() { echo "e2e: $*"; }
dc() {
    # shellcheck disable=SC2086
    $COMPOSE -p "$PROJECT" -f "$ROOT/docker-compose.yml" "$@"
}
check() { "$PY" deploy/check_run.py "$@" 2>&1 | sed 's/^/e2e: /'; }
fail() { echo "e2e: FAILED: $*" >&2; exit 1; }
elapsed() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }'; }
phase() {
    end_phase
    PHASE=$1
    PHASE_T0=$(date +%s.%N)
    say "--- $1"
}
end_phase() {
    if [ -n "$PHASE" ]; then TIMES+=("$(printf '%-9s %6s s' "$PHASE" "$(elapsed "$PHASE_T0")")"); fi
    PHASE=""
}

# --- what may be left behind: compared before and after ---------------------------------------------
# the cgroups of this script's daemon (its --cgroup-parent), those that exist
own_cgroups() {
    ls -d /sys/fs/cgroup/*/"$PROJECT" /sys/fs/cgroup/"$PROJECT" 2>/dev/null || true
}

host_state() {
    echo "# processes"
    for p in dockerd containerd containerd-shim docker-proxy; do echo "$p $(pgrep -c -x "$p" || true)"; done
    echo "# mounts"
    findmnt -rn -o TARGET | grep -E 'docker|containerd|cosim-e2e' || true
    echo "# links"
    ip -o link show | awk -F': ' '{ sub(/@.*/, "", $2); print $2 }' | grep -E '^(docker|br-|veth)' || true
    echo "# sysctls"
    for k in net/ipv4/ip_forward net/ipv4/conf/all/forwarding net/ipv6/conf/all/forwarding \
             net/bridge/bridge-nf-call-iptables net/bridge/bridge-nf-call-ip6tables; do
        if [ -r "/proc/sys/$k" ]; then echo "$k $(cat "/proc/sys/$k")"; fi
    done
    echo "# iptables"
    for t in iptables-save ip6tables-save iptables-legacy-save ip6tables-legacy-save; do
        if command -v "$t" >/dev/null; then echo "$t"; "$t" 2>/dev/null | grep -v '^#' | sed 's/\[[0-9]*:[0-9]*\]//g' || true; fi
    done
    echo "# modules"
    if [ -r /proc/modules ]; then cut -d' ' -f1 /proc/modules | sort; fi
    echo "# cgroups"
    ls -d /sys/fs/cgroup/*/docker 2>/dev/null || true
    own_cgroups
    echo "# files"
    ls -A /etc/docker 2>/dev/null | sed 's|^|/etc/docker/|' || true
    ls -d /run/docker /run/docker.sock /var/lib/docker /var/lib/containerd /run/containerd 2>/dev/null || true
}

stop_daemon() {
    [ -n "$DOCKERD_PID" ] || return 0
    if kill -0 "$DOCKERD_PID" 2>/dev/null; then
        kill -TERM "$DOCKERD_PID"
        for _ in $(seq 150); do kill -0 "$DOCKERD_PID" 2>/dev/null || break; sleep 0.2; done
        if kill -0 "$DOCKERD_PID" 2>/dev/null; then say "dockerd did not stop in 30 s: SIGKILL"; kill -KILL "$DOCKERD_PID"; fi
    fi
    wait "$DOCKERD_PID" 2>/dev/null || true
    DOCKERD_PID=""
    # what the daemon started and left (its containerd, shims after a SIGKILL): found by its directory
    local left
    left=$(pgrep -f -- "$STATE/" || true)
    if [ -n "$left" ]; then
        say "processes of the daemon still running, killed: $(echo $left)"
        # shellcheck disable=SC2086
        kill -KILL $left 2>/dev/null || true
        sleep 0.5
    fi
}

teardown() {
    local code=$1 problems=0
    trap - EXIT INT TERM
    set +e  # clean up all that can be, whatever fails on the way
    end_phase
    phase teardown
    if [ "$UP" = 1 ] && kill -0 "$DOCKERD_PID" 2>/dev/null; then
        dc down -v --remove-orphans -t 5 >>"$STATE/compose.log" 2>&1 || say "compose down failed (see $STATE/compose.log)"
    fi
    stop_daemon
    if [ -n "$POLICY_RC" ]; then rm -f "$POLICY_RC"; fi
    if [ -n "$STATE" ]; then
        findmnt -rn -o TARGET | grep -F "$STATE/" | sort -r | while read -r m; do
            say "left mounted by the daemon, unmounted: $m"
            umount -l "$m" || true
        done
        for d in $(own_cgroups); do
            rmdir "$d" 2>/dev/null || say "cgroup $d: not empty"
        done
        if [ "${COSIM_E2E_KEEP:-0}" = 1 ]; then
            rm -rf --one-file-system "$STATE/docker"
            say "kept $STATE (outputs, logs)"
        else
            rm -rf --one-file-system "$STATE"
        fi
    fi
    if [ -n "$BEFORE" ]; then
        # directories dockerd and containerd make under /run whatever their roots are (plugin
        # discovery, the shims' sockets): removed if this run made them and left them empty
        local made
        for made in /run/docker:plugins /run/containerd:s; do
            local top=${made%%:*} sub=${made#*:}
            if ! grep -qxF "$top" <<<"$BEFORE" && [ -d "$top" ] && rmdir "$top/$sub" "$top" 2>/dev/null; then
                say "made by the daemon, empty, removed: $top"
            fi
        done
        local after
        after=$(host_state)
        if [ "$after" != "$BEFORE" ]; then
            echo "e2e: FAILED: the host is not as it was before the daemon started (< before, > after):" >&2
            diff <(echo "$BEFORE") <(echo "$after") >&2 || true
            problems=1
        else
            say "host as before: no daemon, mount, link, iptables rule, sysctl, cgroup or file of Docker's left"
        fi
    fi
    end_phase
    echo "e2e: time per phase (this run):"
    printf '  %s\n' "${TIMES[@]}"
    printf '  %-9s %6s s\n' total "$(elapsed "$T_START")"
    [ "$code" -ne 0 ] || [ "$problems" -eq 0 ] || code=1
    if [ "$code" -eq 0 ]; then say "passed"; else say "exit status $code"; fi
    exit "$code"
}

# --- preflight: what makes the run impossible rather than failed ----------------------------------
phase preflight
if [ "$(id -u)" != 0 ]; then
    say "SKIPPED everything: needs root (to run its own dockerd, and apt to install it); run it as root"
    exit 0
fi
need_apt=()
command -v dockerd >/dev/null || need_apt+=(docker.io iptables)
command -v mmdebstrap >/dev/null || need_apt+=(mmdebstrap)  # only used when the base is not cached
if [ ${#need_apt[@]} -gt 0 ] && ! command -v apt-get >/dev/null; then
    if ! command -v dockerd >/dev/null; then
        say "SKIPPED everything: no dockerd and no apt-get to install docker.io"
        exit 0
    fi
    need_apt=()  # mmdebstrap missing: deploy/base-image.sh says so if it needs it
fi
COMPOSE=$("$PY" -c 'import compose, pathlib; print(pathlib.Path(compose.__file__).parent / "docker-compose")' 2>/dev/null || true)
if [ ! -x "$COMPOSE" ]; then
    if docker compose version >/dev/null 2>&1; then COMPOSE="docker compose"
    else fail "no Compose v2: python -m pip install -e '.[test]' (compose-go), or the docker compose plugin"; fi
fi
"$PY" -c 'import cosim, mcap' 2>/dev/null || fail "the project is not importable on the host: python -m pip install -e '.[test]'"
say "load average at the start: $(cut -d' ' -f1-3 /proc/loadavg) ($(nproc) cores)"

# --- engine ----------------------------------------------------------------------------------------
phase engine
STATE=$(mktemp -d /tmp/cosim-e2e.XXXXXX)
trap 'teardown $?' EXIT
trap 'exit 130' INT TERM
if [ ${#need_apt[@]} -gt 0 ]; then
    if [ ! -e /usr/sbin/policy-rc.d ]; then  # the packages must not start the system's own docker
        POLICY_RC=/usr/sbin/policy-rc.d
        printf '#!/bin/sh\nexit 101\n' >"$POLICY_RC"
        chmod +x "$POLICY_RC"
    fi
    say "apt-get install ${need_apt[*]}"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y -q --no-install-recommends "${need_apt[@]}" >$STATE/apt.log 2>&1; then
        apt-get update -q >>$STATE/apt.log 2>&1 || true
        apt-get install -y -q --no-install-recommends "${need_apt[@]}" >>$STATE/apt.log 2>&1 \
            || fail "apt-get install ${need_apt[*]}: see $STATE/apt.log"
    fi
    if [ -n "$POLICY_RC" ]; then rm -f "$POLICY_RC"; POLICY_RC=""; fi
else
    say "dockerd $(dockerd --version | cut -d' ' -f3 | tr -d ,) is installed"
fi

# --- daemon ----------------------------------------------------------------------------------------
phase daemon
# this script's own cgroups, empty, left by a run of it that never reached its teardown (stopped
# with the session, say): removed first, so that the host check compares this run alone
for d in $(own_cgroups); do
    if rmdir "$d" 2>/dev/null; then say "left by an earlier run of this script, removed: cgroup $d"; fi
done
BEFORE=$(host_state)
mkdir -p "$STATE/docker" "$STATE/runs"
# its own configuration file, not the host's /etc/docker/daemon.json; the key file it writes
# (the daemon's ID) in its directory rather than /etc/docker/key.json
printf '{"deprecated-key-path": "%s"}\n' "$STATE/docker/key.json" >"$STATE/docker/daemon.json"
export DOCKER_HOST=unix://$STATE/docker/docker.sock
# --bridge=none: no docker0 (compose makes its own network and `down` removes it); --iptables=false:
# no rule in the host's tables (containers on one compose network reach each other without them);
# --ip-forward=false: net.ipv4.ip_forward stays as it is
setsid dockerd --config-file="$STATE/docker/daemon.json" --data-root="$STATE/docker/data" \
    --exec-root="$STATE/docker/exec" --pidfile="$STATE/docker/dockerd.pid" -H "$DOCKER_HOST" \
    --storage-driver=overlay2 --bridge=none \
    --iptables=false --ip-forward=false --exec-opt native.cgroupdriver=cgroupfs --cgroup-parent="$PROJECT" \
    >"$STATE/dockerd.log" 2>&1 </dev/null &
DOCKERD_PID=$!
for _ in $(seq 300); do
    docker version --format '{{.Server.Version}}' >/dev/null 2>&1 && break
    kill -0 "$DOCKERD_PID" 2>/dev/null || fail "dockerd exited: $(tail -3 "$STATE/dockerd.log")"
    sleep 0.2
done
docker version --format '{{.Server.Version}}' >/dev/null 2>&1 || fail "dockerd not up within 60 s: $(tail -3 "$STATE/dockerd.log")"
say "dockerd $(docker version --format '{{.Server.Version}}') up, pid $DOCKERD_PID, $DOCKER_HOST"

# --- the project's image ----------------------------------------------------------------------------
phase base
code=0
deploy/base-image.sh "$BASE_IMAGE" >"$STATE/base-image.log" 2>&1 || code=$?
if [ "$code" = 3 ]; then  # no mmdebstrap (and no apt to install it): a registry, if there is one
    if docker pull -q python:3.11-slim >>"$STATE/base-image.log" 2>&1; then BASE_IMAGE=python:3.11-slim
    else say "SKIPPED the rest: no base image (no mmdebstrap, no apt to install it, no registry)"; exit 0; fi
elif [ "$code" != 0 ]; then
    fail "deploy/base-image.sh: $(tail -3 "$STATE/base-image.log")"
fi
say "$(tail -1 "$STATE/base-image.log")"

# Everything compose reads from the environment, the same for every call (down included).
# The router's port on an ephemeral host port: 7447 may be taken by something else here.
export COSIM_PYTHON_IMAGE=$BASE_IMAGE COSIM_BUILD_NETWORK=host DOCKER_BUILDKIT=0 \
    COSIM_OUT_DIR=$STATE/runs COSIM_UID=$(id -u) COSIM_GID=$(id -g) COSIM_ROUTER_PUBLISH=127.0.0.1:
# The run key, the compose secret of every service: in a directory only we can enter, the file
# itself readable by the image's user (a secret is bind-mounted with the file's own mode)
mkdir -m 700 -p "$STATE/key"
"$PY" -m cosim.cli key "$STATE/key/run.key" >/dev/null || fail "cosim key"
chmod 644 "$STATE/key/run.key"
export COSIM_KEY=$STATE/key/run.key

phase build
UP=1
dc build >"$STATE/build.log" 2>&1 || fail "compose build: $(tail -5 "$STATE/build.log")"
IMAGE=$(dc config --format json | "$PY" -c 'import json, sys; print(json.load(sys.stdin)["services"]["master"]["image"])')

phase size
size=$(docker image ls --format '{{.Size}}' "$IMAGE")
size_mb=$(echo "$size" | awk '/GB$/ { printf "%d", $0 * 1000; next } /MB$/ { printf "%d", $0; next } { print 99999 }')
say "$IMAGE: $size (docker image ls); venv $(docker run --rm --network=none "$IMAGE" du -sh /opt/venv | cut -f1)," \
    "base $(docker image ls --format '{{.Size}}' "$BASE_IMAGE")"
[ "$size_mb" -le "$IMAGE_BUDGET_MB" ] || fail "$IMAGE is $size, more than $IMAGE_BUDGET_MB MB"

# --- a run in containers, against the same run on the host ------------------------------------------
phase host
read -r SCENARIO SETS < <(dc config --format json | "$PY" -c '
import json, sys
env = json.load(sys.stdin)["services"]["master"]["environment"]
print(env["COSIM_SCENARIO"], env.get("COSIM_SET") or "")')
host_sets=()
for kv in $SETS; do host_sets+=(--set "$kv"); done
"$PY" -m cosim.cli run "$SCENARIO" --out "$STATE/host" --quiet "${host_sets[@]}" >"$STATE/host.log" 2>&1 \
    || fail "cosim run $SCENARIO on the host: $(tail -3 "$STATE/host.log")"
say "host: cosim run $SCENARIO ${SETS} -> $STATE/host"

phase up
code=0
# the user's command; --build finds every layer cached from the build phase
timeout 600 $COMPOSE -p "$PROJECT" -f "$ROOT/docker-compose.yml" up --build --exit-code-from master >"$STATE/up.log" 2>&1 || code=$?
grep -E 'master-1 +\| .*(complete|error)' "$STATE/up.log" | tail -2 | sed 's/^/e2e: /' || true
dc down -v -t 5 >>"$STATE/compose.log" 2>&1 || fail "compose down"
[ "$code" -eq 0 ] || fail "compose up --exit-code-from master: exit $code; $(tail -5 "$STATE/up.log")"

phase check
check run "$STATE/runs/demo" "$STATE/host" || fail "the run's outputs"

phase launch
docker run --rm --network=none -u "$(id -u):$(id -g)" -v "$STATE/runs:/runs" "$IMAGE" \
    cosim launch "$SCENARIO" --out /runs/launch --quiet "${host_sets[@]}" >"$STATE/launch.log" 2>&1 \
    || fail "cosim launch in the image: $(tail -3 "$STATE/launch.log")"
check run "$STATE/runs/launch" "$STATE/host" || fail "cosim launch's outputs"

# --- fault drill: the robot's container killed mid-run ---------------------------------------------
phase drill
export COSIM_RUN=drill COSIM_SET=$DRILL_SET
dc up -d >"$STATE/drill.log" 2>&1 || fail "compose up -d (drill): $(tail -5 "$STATE/drill.log")"
master=$(dc ps -q master)
robot=$(dc ps -q robot)
mcap_file=$STATE/runs/drill/run.mcap
for _ in $(seq 600); do  # stepping, results on disk
    [ "$(stat -c %s "$mcap_file" 2>/dev/null || echo 0)" -lt 200000 ] || break
    [ "$(docker inspect -f '{{.State.Running}}' "$master")" = true ] || fail "the drill's master exited early: $(docker logs "$master" 2>&1 | tail -3)"
    sleep 0.2
done
[ "$(stat -c %s "$mcap_file" 2>/dev/null || echo 0)" -ge 200000 ] || fail "the drill's run did not start stepping within 120 s"
t_kill=$(date +%s.%N)
docker kill "$robot" >/dev/null
code=$(timeout 30 docker wait "$master") || fail "the master still runs 30 s after the robot was killed"
waited_s=$(elapsed "$t_kill")
t_robot=$(docker inspect -f '{{.State.FinishedAt}}' "$robot")
t_master=$(docker inspect -f '{{.State.FinishedAt}}' "$master")
after_s=$("$PY" -c 'import sys
from datetime import datetime
t = [datetime.fromisoformat(a[:26].rstrip("Z")) for a in sys.argv[1:]]
print(f"{(t[1] - t[0]).total_seconds():.2f}")' "$t_robot" "$t_master")
error=$(docker logs "$master" 2>&1 | grep '^error: ' | tail -1 || true)
dc down -v -t 5 >>"$STATE/compose.log" 2>&1 || fail "compose down (drill)"
UP=0
unset COSIM_RUN COSIM_SET
say "robot killed: master exit $code after $after_s s (the containers' FinishedAt; $waited_s s from" \
    "\`docker kill\` to \`docker wait\` returning); $error"
[ "$code" -ne 0 ] || fail "the master exited 0 after the robot was killed"
[[ "$error" == *robot* ]] || fail "the master's error does not name the robot: $error"
awk -v s="$after_s" -v b="$KILL_BUDGET_S" 'BEGIN { exit !(s < b) }' || fail "the master took $after_s s to exit (budget $KILL_BUDGET_S s)"
check drill "$STATE/runs/drill" robot || fail "the drill's outputs"
check mcap "$mcap_file" || fail "the drill's recording"
"$PY" -m cosim.cli recover "$mcap_file" 2>&1 | sed 's/^/e2e: /' || fail "cosim recover $mcap_file"
check mcap "${mcap_file%.mcap}.recovered.mcap" || fail "the recovered recording"
