#!/usr/bin/env bash
# What a hand-started `cosim record` keeps when its TCP link to a participant breaks mid-run.
#
#     sudo bash bench/recorder_link_cut.sh
#
# The short scenario as master, robot and workpiece by hand (jacobi, h = 1e-5 s, 45,000 steps) and a
# recorder, twice: connected to the master only (its links to the participants made by Zenoh's
# gossip), then to the master and the robot's endpoint. Once the recording holds 1 MB, every TCP
# connection between the recorder and the robot is killed (`ss -K`, root). Zenoh re-dials a link
# it was configured with, never one gossip made: the recorder's own verdict says what it lost.
set -u
cd "$(dirname "$0")/.."
[ "$(id -u)" = 0 ] || { echo "recorder_link_cut: needs root (ss -K)"; exit 2; }
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null; rm -rf "$tmp"' EXIT
python -m cosim.cli key "$tmp/key" >/dev/null
export COSIM_KEY_FILE="$tmp/key" PYTHONUNBUFFERED=1
port() { python -c 'from cosim.transport import free_port; print(free_port())'; }
for variant in gossip configured; do
  d="$tmp/$variant"; mkdir -p "$d"
  ep="tcp/127.0.0.1:$(port)"; own="tcp/127.0.0.1:$(port)"
  extra=(); [ "$variant" = configured ] && extra=(--connect "$own")
  python -m master_node scenarios/short.toml --out "$d/out" --run cut --listen "$ep" --quiet \
      --set cosim.macro_step_s=1e-5 --set cosim.scheme=jacobi > "$d/master.log" 2>&1 &
  python -m cosim.cli record --run cut --connect "$ep" "${extra[@]}" --out "$d/rec.mcap" > "$d/rec.log" 2>&1 &
  rec=$!
  for _ in $(seq 300); do grep -q recording "$d/rec.log" && break; sleep 0.1; done
  python -m robot_node --run cut --connect "$ep" --listen "$own" > "$d/robot.log" 2>&1 &
  robot=$!
  python -m workpiece_node --run cut --connect "$ep" --connect "$own" > "$d/workpiece.log" 2>&1 &
  for _ in $(seq 1200); do [ -f "$d/rec.mcap" ] && [ "$(stat -c %s "$d/rec.mcap")" -gt 1000000 ] && break; sleep 0.05; done
  ports=$(ss -tnpH | grep "pid=$robot," | awk '{print $4}' | sed 's/.*://' | sort -u)
  cut=0
  while read -r _ _ _ local peer _; do
    for p in $ports; do
      if [ "${peer##*:}" = "$p" ]; then
        ss -K "( sport = :${local##*:} and dport = :$p )" >/dev/null 2>&1 && cut=$((cut + 1))
      fi
    done
  done < <(ss -tnpH | grep "pid=$rec,")
  wait "$rec"; code=$?
  wait
  echo "$variant: $cut link(s) cut; recorder exit $code: $(grep -h 'incomplete\|^recorded' "$d/rec.log" | tail -1)"
done
