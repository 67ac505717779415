#!/usr/bin/env bash
# Two commits' implicit steps, alternated: what a code change buys on a noisy machine.
#
#     bench/implicit_ab.sh BASE [CASES] [ROUNDS] [WORKER ARGS...]
#     bench/implicit_ab.sh e7ee0d0 sand2d,snow2d 6 --steps 10
#
# Runs `pnetsim.bench_implicit --worker CASE --energy elastic` ROUNDS times for BASE (a git
# worktree in a temporary directory) and for the working tree, alternating, and prints per case
# the minimum and the median of each one's implicit and explicit step times and of K. On this
# shared 2-core machine one run's wall times drift by ±15 % between minutes; the alternation
# spreads the drift over both, and the minimum is the least disturbed run.
set -euo pipefail
base=${1:?usage: bench/implicit_ab.sh BASE [CASES] [ROUNDS] [WORKER ARGS...]}
cases=${2:-sand2d}
rounds=${3:-6}
shift $(($# < 3 ? $# : 3))
here=$(cd "$(dirname "$0")/.." && pwd)
py="$here/.venv/bin/python"
tree=$(mktemp -d)
records=$(mktemp)
trap 'git -C "$here" worktree remove --force "$tree" >/dev/null 2>&1 || true; rm -f "$records"' EXIT
git -C "$here" worktree add --detach --force "$tree" "$base" >/dev/null 2>&1
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
for case in ${cases//,/ }; do
    for _ in $(seq "$rounds"); do
        for label in base head; do
            dir=$here
            [ "$label" = base ] && dir=$tree
            (cd "$dir" && PYTHONPATH="$dir" "$py" -m pnetsim.bench_implicit --worker "$case" \
                --energy elastic "$@" -- 2>/dev/null) |
                sed -n "s/^pnetsim-bench-record: /$label /p" >>"$records"
        done
    done
done
echo "base = $(git -C "$here" rev-parse --short "$base"), head = the working tree" \
    "($(git -C "$here" rev-parse --short HEAD)$(git -C "$here" diff --quiet || echo ', modified'))"
"$py" - "$records" <<'EOF'
import json
import statistics
import sys

runs = {}
for line in open(sys.argv[1]):
    label, _, record = line.partition(" ")
    r = json.loads(record)
    runs.setdefault((r["case"], label), []).append(r)
print(f"{'case':14s} {'tree':5s} runs  t_imp ms min  median  t_exp ms min  median  K median")
for (case, label), rs in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1] != "base")):
    ti = [1e3 * r["t_implicit"] for r in rs]
    te = [1e3 * r["t_explicit"] for r in rs]
    k = statistics.median(r["K"] for r in rs)
    print(
        f"{case:14s} {label:5s} {len(rs):4d} {min(ti):12.1f} {statistics.median(ti):7.1f}"
        f" {min(te):12.2f} {statistics.median(te):7.2f} {k:9.1f}"
    )
EOF
