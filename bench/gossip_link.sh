#!/usr/bin/env bash
# How often hand-started peers fail to link through Zenoh's gossip, with and without the door
# (Zenoh user/password from the run key, docs/protocol.md "Trust"): master, robot and workpiece
# started by hand, the participants given only --connect MASTER, N runs each way.
#
#   N=6 bash bench/gossip_link.sh
#
# Measured here (2026-12-16, two sets of 6): door on 2 of 12 runs failed ("no data-plane link"),
# door off 0 of 12. With gossip's greater-zid strategy (2026-12-17): door on 2 of 44, door off 0 of 20.
set -u
cd "$(dirname "$0")/.."
N=${N:-6}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python -m cosim.cli key "$work/run.key" >/dev/null
export COSIM_KEY_FILE=$work/run.key
for door in 1 0; do
    ok=0; bad=0
    for i in $(seq 1 "$N"); do
        port=$(python -c "from cosim.transport import free_port; print(free_port())")
        COSIM_ZENOH_AUTH=$door python -m master_node scenarios/short.toml --out "$work/out-$door-$i" --run "g$door$i" \
            --listen "tcp/127.0.0.1:$port" --quiet --set scenario.duration_s=0.05 --set cosim.macro_step_s=1e-4 \
            2>"$work/master-$door-$i.log" &
        master=$!
        for role in robot workpiece; do
            COSIM_ZENOH_AUTH=$door python -m "${role}_node" --run "g$door$i" --connect "tcp/127.0.0.1:$port" \
                2>"$work/$role-$door-$i.log" &
        done
        if wait "$master"; then ok=$((ok + 1)); else bad=$((bad + 1)); fi
        wait
    done
    echo "door $door: $ok of $N runs linked, $bad failed"
done
