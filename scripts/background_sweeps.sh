#!/usr/bin/env bash
# The long result sweeps (scripts/reference_sweep.sh, scripts/task_suite_sweep.sh) run from git
# worktrees, so that their code stays fixed while this checkout changes; their results are copied
# back here and committed between sessions. Resumable at every step: a run resumes from its last
# checkpoint, a finished one is skipped.
#
#   bash scripts/background_sweeps.sh collect   # the worktrees' runs into this checkout (then redraw, commit)
#   bash scripts/background_sweeps.sh redraw    # the figures, tables, statements and the pages' result tables
#   bash scripts/background_sweeps.sh start     # (re)create idle worktrees at HEAD and start what is not running
#   bash scripts/background_sweeps.sh status    # what runs, and where each run stands (iterations, pace, time left)
#
# The reference sweep has the cores first (nice 10); the task suite takes what is left (nice 19), one run
# at a time, its hopper arms and then its Meta-World tasks. Once the reference sweep is done, its core
# goes to the suite too: a second suite process in the suite's worktree, its Meta-World runs in reverse
# order (task_suite reverse=true), until it meets the first at a run the other holds (the run lock
# gives that run to one of them; the other stops, its log naming the run). SWEEP_WORKTREE and
# SUITE_WORKTREE (default: ../sweep and ../suite beside this checkout) move them, SWEEP_LOG_DIR
# (default /tmp) their logs.
set -euo pipefail
cd "$(dirname "$0")/.."
main=$PWD
sweep=${SWEEP_WORKTREE:-$(dirname "$main")/sweep}
suite=${SUITE_WORKTREE:-$(dirname "$main")/suite}
worktrees=("$sweep" "$suite")
log_dir=${SWEEP_LOG_DIR:-/tmp}  # where the started sweeps write their logs
results=(box_pushing_reference task_suite)  # what each of them writes
hopper="only=[hopper_jump,hopper_jump_observation,hopper_jump_bmp_hold,hopper_jump_bmp_fine,hopper_jump_reference_schedules]"
metaworld="only=[reach,push,pick_place,door_open,button_press,reach_uniform_goals]"

running() {  # the PIDs of sweep processes (the scripts, erl's experiments and trainers) working in worktree $1
    local pid
    for pid in $(pgrep -f "_sweep\.sh|erl\.experiments|erl\.train|erl/train\.py" || true); do
        case "$(readlink "/proc/$pid/cwd" 2>/dev/null)" in "$1" | "$1"/*) echo "$pid" ;; esac
    done
}

collect() {  # the worktrees' (all, or those of the indices given) runs and final evaluations into this checkout, migrated
    # Only what the sweeps compute: the run directories (without locks and half-written files) and the
    # final evaluations' CSVs. The figures and tables are redrawn here from them (skip_train=true), and
    # the pages (README.md, ...) are this checkout's; a worktree's copy of the other sweep's results is
    # its commit's, older than the other worktree's, so each brings only its own. And of its own only
    # what its sweep wrote since the worktree's commit (git's modified and untracked files): a file as
    # the worktree's commit has it is this checkout's or older (e.g. a final evaluation computed here
    # since, over more seeds), never newer.
    local i f src rel ids=("$@") changed keep
    [ ${#ids[@]} -gt 0 ] || ids=(0 1)
    for i in "${ids[@]}"; do
        src="${worktrees[i]}/docs/results/${results[i]}"
        [ -d "$src" ] || continue
        mkdir -p "$main/docs/results/${results[i]}"
        git -C "${worktrees[i]}" update-index -q --refresh > /dev/null || true  # -m: changed content, not a touched file
        mapfile -d '' -t changed < <(git -C "${worktrees[i]}" ls-files -z -m -o --exclude-standard -- "docs/results/${results[i]}")
        keep=()
        for f in "${changed[@]}"; do
            rel=${f#"docs/results/${results[i]}/"}
            case "$rel" in */runs/* | *final_eval*.csv) ;; *) continue ;; esac
            case "$(basename "$rel")" in .lock | *.tmp) continue ;; esac
            [ -f "$src/$rel" ] && keep+=("$rel")  # -m lists deleted files too
        done
        if [ ${#keep[@]} -gt 0 ]; then
            printf '%s\0' "${keep[@]}" | tar -C "$src" --null -T - -cf - | tar -C "$main/docs/results/${results[i]}" -xf -
        fi
        # erl refuses a checkpoint whose config lacks a key of today's schemas: runs written by a
        # worktree's older code get the keys added since, with the values they ran with (idempotent)
        python3 scripts/migrate_docs_results_once.py "docs/results/${results[i]}" > /dev/null
    done
    # a sweep started again visits its finished runs too; erl.train then only appends "nothing to do" to
    # their train.log. Such a log (its run's checkpoint and metrics unchanged) stays as committed, so that
    # collecting brings only what was computed
    local log dir logs
    mapfile -t logs < <(git -C "$main" diff --name-only -- 'docs/results/*/train.log')  # listed before git writes
    for log in "${logs[@]}"; do
        dir=$(dirname "$log")
        if git -C "$main" diff --quiet -- "$dir/checkpoint.pt" "$dir/metrics.csv"; then
            git -C "$main" checkout -q -- "$log"
        fi
    done
    git -C "$main" status --short -- docs/results | head -20
}

fresh_worktree() {  # a worktree at this checkout's HEAD, unless a sweep still runs in it
    local wt=$1
    if [ -n "$(running "$wt")" ]; then
        echo "$wt: a sweep runs there; left as it is"
        return 1
    fi
    if [ -d "$wt" ]; then
        git -C "$main" worktree remove --force "$wt"
    fi
    git -C "$main" worktree add --detach "$wt" HEAD >/dev/null
    echo "$wt: at $(git -C "$wt" rev-parse --short HEAD)"
}

report() {  # run report command "$@" named $1; a failure (e.g. no finished run yet) is said, not fatal
    local name=$1 out
    shift
    if out=$("$@" 2>&1); then
        echo "redrew $name"
        grep "not reported" <<< "$out" || true
    else
        echo "$name: not redrawn: $(grep -E "Error|nothing to report" <<< "$out" | tail -1)"
    fi
}

redraw() {  # every report from the runs in this checkout, finished runs only (the sweeps may still run)
    # the final evaluations are the sweeps' own (collected with the runs); a report only reads them
    local arm dir tasks=()
    for arm in ${ARMS:-random_start random_start_reference_schedules fixed_start bmp_weights_scale_1 bbrl_prodmp_tau_1_5 \
                bbrl_lr_decay}; do  # reference_sweep.sh's, and the record bbrl_lr_decay
        [ -d "$main/docs/results/box_pushing_reference/$arm/runs" ] || continue
        report "box_pushing_reference/$arm" python3 -m erl.experiments.box_pushing --config-name box_pushing_reference \
            size=medium arm="$arm" skip_train=true finished_only=true
    done
    for dir in "$main"/docs/results/task_suite/*/runs; do
        [ -d "$dir" ] && tasks+=("$(basename "$(dirname "$dir")")")
    done
    if [ ${#tasks[@]} -gt 0 ]; then
        report "task_suite (${tasks[*]})" python3 -m erl.experiments.task_suite size=medium skip_train=true \
            finished_only=true final_eval=false "only=[$(IFS=,; echo "${tasks[*]}")]"
    fi
    # every page's result tables from the CSVs just written (tests/test_readme_tables.py fails on a stale one)
    (cd "$main" && python3 -m erl.experiments.readme_tables)
    git -C "$main" status --short -- docs/results README.md | head -20
}

start() {
    # what an idle worktree wrote since the last collect (a session that ended with it running) comes
    # back first, before fresh_worktree replaces it: a fresh worktree starts from this checkout's
    # committed results. A worktree whose sweep still runs is left alone, and not collected here.
    local i idle=()
    for i in 0 1; do
        [ -z "$(running "${worktrees[i]}")" ] && idle+=("$i")
    done
    if [ ${#idle[@]} -gt 0 ]; then
        collect "${idle[@]}" > /dev/null
    fi
    if [ -n "$(git -C "$main" status --porcelain -- docs/results)" ]; then
        echo "docs/results has uncommitted changes (the worktrees' newest results, collected now?): commit them," \
             "then run start again, so that the new worktrees resume from them" >&2
        git -C "$main" status --short -- docs/results | head -10 >&2
        exit 1
    fi
    local sweep_idle=false suite_idle=false
    fresh_worktree "$sweep" && sweep_idle=true
    fresh_worktree "$suite" && suite_idle=true  # before the reference sweep starts: it ends in there
    if $sweep_idle; then
        (cd "$sweep" && nohup nice -n 10 bash -c "bash scripts/reference_sweep.sh > '$log_dir/reference_sweep.log' 2>&1 \
            && cd '$suite' && nice -n 9 bash scripts/task_suite_sweep.sh '$metaworld' reverse=true launcher=null \
            final_eval_jobs=1 > '$log_dir/task_suite_sweep_reverse.log' 2>&1" > /dev/null 2>&1 &)
        echo "reference sweep started (log $log_dir/reference_sweep.log), then the task suite's Meta-World" \
             "runs from their other end (log $log_dir/task_suite_sweep_reverse.log)"
    fi
    if $suite_idle; then
        (cd "$suite" && nohup nice -n 19 bash -c "bash scripts/task_suite_sweep.sh '$hopper' launcher=null final_eval_jobs=1 \
            && bash scripts/task_suite_sweep.sh '$metaworld' launcher=null final_eval_jobs=1" \
            > "$log_dir/task_suite_sweep.log" 2>&1 &)
        echo "task suite started (log $log_dir/task_suite_sweep.log)"
    fi
}

progress() {  # per metrics.csv path given: "<path>: <rows> of <iterations> iterations", and for an unfinished run its pace and time left
    python3 - "$@" <<'PY'
import math, statistics, sys
from pathlib import Path

import yaml

from erl.run.metrics import read_metrics

for arg in sys.argv[1:]:
    metrics = Path(arg)
    rows = read_metrics(metrics)
    config = metrics.parent / "config.yaml"
    total = int(yaml.safe_load(config.read_text()).get("iterations", 0)) if config.exists() else 0
    line = f"{len(rows)} of {total or '?'} iterations"
    recent = [r["perf/iteration_s"] for r in rows[-10:] if not math.isnan(r.get("perf/iteration_s", math.nan))]
    if recent and total and len(rows) < total:
        pace = statistics.median(recent)
        line += f", {pace:.0f} s per iteration at its last pace, about {(total - len(rows)) * pace / 3600:.1f} h of it left"
    print(f"{arg}: {line}")
PY
}

status() {
    local i wt files
    for i in 0 1; do
        wt=${worktrees[i]}
        echo "== $wt ($(git -C "$wt" rev-parse --short HEAD 2>/dev/null || echo 'no worktree'))"
        [ -d "$wt/docs/results/${results[i]}" ] || continue
        mapfile -t files < <(cd "$wt/docs/results" && find "${results[i]}" -name metrics.csv | sort)
        [ ${#files[@]} -gt 0 ] && (cd "$wt/docs/results" && progress "${files[@]}") | sed 's/^/  /'
    done
    pgrep -fa "erl.train -m" | cut -c1-160 || echo "no sweep runs"
}

case "${1:-}" in
    collect) collect ;;
    redraw) redraw ;;
    start) start ;;
    status) status ;;
    *) echo "usage: $0 collect|redraw|start|status" >&2; exit 2 ;;
esac
