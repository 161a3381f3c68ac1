# What a change bought, measured in one run: `cosim launch` of the paper scenario from an earlier
# commit and from this checkout, interleaved (this shared VM drifts by 20 % between minutes, so
# single runs of either say little), stepping and whole-run seconds from each summary.json.
#
#     bash bench/ab_commits.sh COMMIT [PAIRS] [SECONDS]     (defaults: 4 pairs, 1 s simulated)
#
# The earlier commit is checked out in a temporary worktree and run through PYTHONPATH; its numba
# kernels compile once first (a warm-up run of each tree, not counted).
set -eu
old=${1:?usage: bash bench/ab_commits.sh COMMIT [PAIRS] [SECONDS]}
pairs=${2:-4}
seconds=${3:-1}
here=$(cd "$(dirname "$0")/.." && pwd)
tmp=$(mktemp -d)
trap 'git -C "$here" worktree remove --force "$tmp/old" >/dev/null 2>&1 || true; rm -rf "$tmp"' EXIT
git -C "$here" worktree add -q --detach "$tmp/old" "$old"
run() {  # tree scheme duration -> "stepping_s total_s"
    (cd "$1" && PYTHONPATH="$1" python -m cosim.cli launch scenarios/paper.toml --out "$tmp/run" --force --quiet \
        --set cosim.macro_step_s=1e-4 --set "scenario.duration_s=$3" --set "cosim.scheme=$2" >/dev/null 2>&1)
    python -c "import json,sys; s=json.load(open(sys.argv[1])); print(s['wall_time_s'], s['total_wall_s'])" \
        "$tmp/run/summary.json"
}
for tree in "$tmp/old" "$here"; do run "$tree" jacobi 0.01 >/dev/null; done
for scheme in iterative jacobi; do
    for _ in $(seq "$pairs"); do
        echo "$scheme $old $(run "$tmp/old" "$scheme" "$seconds")"
        echo "$scheme HEAD $(run "$here" "$scheme" "$seconds")"
    done
done
