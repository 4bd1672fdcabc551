#!/bin/bash
# The queued GPU measurements, several in one device call under one deadline (the device tool
# runs at most 600 s per command and a machine is often taken back between calls):
#
#   JOBS="paper_sweep eval_cold" LIMIT=570 [PAPER_ARGS="--variants temporal,freqfm --backbones pi0"] \
#       bench/device_jobs.sh
#
# Run from a checkout (or a snapshot of one with a REV file) on the device machine; WHEELS is the
# wheelhouse `../shared/tools/device-wheels` built (default: .whl or ../.whl), at the pins:
#   ../shared/tools/device-wheels flax optax orbax-checkpoint mujoco mujoco-mjx \
#       tensorflow-datasets ml-collections tqdm absl-py -c constraints.txt
# Each job's log goes to $OUT/logs/<job>.log with its tail printed; the paper jobs re-pack their
# tables and per-run JSON into $OUT/paper.tar every 20 s, so a call that is cut off still returns
# its finished runs.
# Runs and the dataset live under /tmp/fq: later calls on the same warm machine resume them.
cd "$(dirname "$0")/.." || exit 1
START=$(date +%s); LIMIT=${LIMIT:-570}; OUT=${OUT:-/tmp/out}
left() { echo $(( LIMIT - ($(date +%s) - START) )); }
WHEELS=${WHEELS:-$( [ -d .whl ] && echo .whl || echo ../.whl )}
# A wheelhouse over the carry limit (64 MiB with the tree) travels as
# site.tar.xz: the wheels unpacked into one tree (none has a .data dir, so unpacking is what pip's
# --target would do) and xz-compressed (46 MB), made here with
#   mkdir /tmp/st && for w in .whl/*.whl; do unzip -qo "$w" -d /tmp/st; done &&
#   rm .whl/*.whl && tar -C /tmp/st -cJf .whl/site.tar.xz .
if [ -f "$WHEELS/site.tar.xz" ]; then [ -d /tmp/site ] || python3 -c "import sys, tarfile; \
tarfile.open(sys.argv[1]).extractall('/tmp/site')" "$WHEELS/site.tar.xz"
else python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$WHEELS"/*.whl >/dev/null 2>&1
fi
export PYTHONPATH=/tmp/site:$PWD:$PYTHONPATH MUJOCO_GL=egl
mkdir -p /tmp/fq "$OUT/logs"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
echo "rev $(cat REV 2>/dev/null || git rev-parse --short HEAD) install +$(( $(date +%s) - START )) s"

run() { # name, timeout s, command...: skipped when too little of LIMIT is left
  local name=$1 t=$2; shift 2
  local l; l=$(left); [ "$l" -lt 20 ] && { echo "SKIP $name (left $l s)"; return; }
  [ "$t" -gt "$l" ] && t=$l
  echo "=== $name (timeout $t s) at +$(( $(date +%s) - START )) s"
  timeout "$t" "$@" > "$OUT/logs/$name.log" 2>&1; echo "rc $? after +$(( $(date +%s) - START )) s"
  grep -v -i "warp\|Warning\|warn(\|DEBUG\|jax._src" "$OUT/logs/$name.log" | tail -"${TAILN:-14}"
}
# The device's jax is newer than flax expects: bench/jax_compat first, as every bench script does.
PAPER="import sys, runpy; sys.path.insert(0, '.'); import bench.jax_compat; \
sys.argv = ['scripts/paper_tables.py'] + sys.argv[1:]; \
runpy.run_path('scripts/paper_tables.py', run_name='__main__')"
PAPER_COMMON="--config configs/libero.py --seeds 0 --steps 3000 --episodes 20 --eval_workers 4 \
--set data.dir=/tmp/fq/data --jax_cache /tmp/fq/xla"
pack() { # the paper dirs' tables and per-run JSON (no checkpoints) -> $OUT/paper.tar, atomically
  (cd /tmp/fq && { find paper* -maxdepth 1 -type f; find paper* -path '*/runs/*' \( -name \
    '*.json' -o -name metrics.jsonl -o -name 'results.*' \); find data -name expert_success.json
  } 2>/dev/null | tar -cf "$OUT/.paper.tmp" -T - 2>/dev/null && mv "$OUT/.paper.tmp" "$OUT/paper.tar")
}
paper() { # out dir, extra args...
  local out=$1; shift
  (while sleep 20; do pack; done) & local packer=$!
  # shellcheck disable=SC2086
  TAILN=14 run "$(basename "$out")" "${PAPER_TIMEOUT:-600}" python -c "$PAPER" $PAPER_COMMON \
      --out "$out" "$@" $PAPER_ARGS
  kill $packer; pack
}
DBG=jax._src.compiler,jax._src.compilation_cache
opt_args() { # FLAG SETTING -> args=(FLAG o1 FLAG o2 ...): a setting's options joined by "+"; none
  # is none. For --opt (MuJoCo options) an option named xla_* goes to xlaflags, added to the
  # XLA_FLAGS of that run, instead: ENV_OPTS="none xla_gpu_triton_gemm_any=true" (--option
  # takes XLA's own).
  args=(); xlaflags=""; [ "$2" = none ] && return
  for o in ${2//+/ }; do
    if [ "$1" = --opt ] && [ "${o#xla_}" != "$o" ]; then xlaflags="$xlaflags --$o"; else args+=("$1" "$o"); fi
  done
}
for job in $JOBS; do case $job in
main) # the main command end to end (dataset, training, test evaluation of every task) in
  # /tmp/fq/main; a later call on the same warm machine resumes it where the last one stopped
  resume=(); ls /tmp/fq/main/checkpoints 2>/dev/null | grep -qx "[0-9]*" && resume=(--config.resume=True)
  TAILN=40 run main 600 python -c "import sys, runpy; sys.path.insert(0, '.'); \
import bench.jax_compat; sys.argv = ['train.py'] + sys.argv[1:]; \
runpy.run_path('train.py', run_name='__main__')" --config configs/libero.py \
    --config.train.workdir=/tmp/fq/main --config.data.dir=/tmp/fq/data "${resume[@]}"
  mkdir -p "$OUT/main"
  (cd /tmp/fq/main && find . -maxdepth 2 \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' \
    -o -name '*.png' -o -name '*.csv' \) -not -path './checkpoints/*' | tar -cf - -T -) | tar -C "$OUT/main" -xf -
  find /tmp/fq/data \( -name expert_success.json -o -name quality.json \) -exec cp {} "$OUT/main/" \; ;;
paper) paper /tmp/fq/paper ;;
paper_sweep) paper /tmp/fq/paper_sweep --sweep ;;
study) # the study of record on the human-like dataset (results/study/README.md), run by a
  # daemon in a process session of its own (setsid), which outlives this call: calls made back
  # to back on one warm machine are one process (nothing traced or compiled twice, no run cut
  # off at a call's end). A call starts it where none runs (from a copy of this tree, with the
  # finished runs committed under results/study[/$STUDY]/runs restored, so calls on fresh
  # machines add up), else re-attaches; either way it packs the finished runs into $OUT until LIMIT.
  # STUDY: study (the main and ablation tables, default), jerk_pi0 or jerk_pi05 (the jerk study
  # of that backbone's seed-0 FreqFM policy, JERK_EPISODES test episodes a task, default 5:
  # sized so that the run, which lives only as long as its machine, finishes in one session).
  export STUDY=${STUDY:-study}
  pidfile=/tmp/fq/study.pid
  if ! { [ -f $pidfile ] && kill -0 "$(cat $pidfile)" 2>/dev/null; }; then
    rm -rf /tmp/fq/tree /tmp/fq/study_out && mkdir -p /tmp/fq/tree "/tmp/fq/paper_$STUDY"
    tar --exclude=./.whl -cf - . | tar -C /tmp/fq/tree -xf -
    committed=results/study; [ "$STUDY" = study ] || committed=results/study/$STUDY
    [ -d "$committed/runs" ] && cp -rn "$committed/runs" "/tmp/fq/paper_$STUDY/"
    wheels=$(cd "$WHEELS" 2>/dev/null && pwd)
    (cd /tmp/fq/tree || exit 1  # the job in the background is setsid alone (its pid, no pipe)
     WHEELS="$wheels" JOBS=study_daemon LIMIT=86400 OUT=/tmp/fq/study_out \
       setsid bash bench/device_jobs.sh > /tmp/fq/study.log 2>&1 < /dev/null &
     echo $! > $pidfile)
    echo "study daemon started (pid $(cat $pidfile))"
  else
    echo "study daemon running (pid $(cat $pidfile)): attached"
  fi
  while kill -0 "$(cat $pidfile)" 2>/dev/null && [ "$(left)" -gt 15 ]; do sleep 10; pack; done
  pack; cp /tmp/fq/study_out/logs/*.log /tmp/fq/study.log "$OUT/logs/" 2>/dev/null
  kill -0 "$(cat $pidfile)" 2>/dev/null || echo "study daemon ended: $(tail -3 /tmp/fq/study.log)"
  tr '\r' '\n' 2>/dev/null < "/tmp/fq/study_out/logs/paper_$STUDY.log" | grep "paper_tables\]" \
    | grep -v "compiling\|reset [0-9]* episodes\|: running$\|env built" | tail -"${TAILN:-14}" ;;
study_daemon) # the study job's daemon: the dataset where there is none, then the runner
  PAPER_TIMEOUT=86400
  ls /tmp/fq/data/libero_mjx/*/dataset_info.json >/dev/null 2>&1 || JOBS=data LIMIT=86400 OUT=/tmp/fq/study_out \
    bash bench/device_jobs.sh
  case $STUDY in
    study) paper /tmp/fq/paper_study --sweep --seeds 0,1,2 --variants temporal,freqfm \
        --backbones pi0,pi05 --episodes 50 --sweep_episodes 10 --eval_workers 2 ;;
    jerk_pi0|jerk_pi05) paper "/tmp/fq/paper_$STUDY" --variants freqfm \
        --backbones "${STUDY#jerk_}" --seeds 0 --episodes "${JERK_EPISODES:-5}" --jerk_study \
        --eval_workers 2 ;;
    *) echo "unknown STUDY $STUDY" ;;
  esac ;;
eval_cold|eval_warm) JAX_DEBUG_LOG_MODULES=$DBG TAILN=10 run "$job" 400 \
    python bench/eval.py --episodes 50 --compile_cache /tmp/fq/xla_eval
  grep -i "jit_program" "$OUT/logs/$job.log" | cut -c1-200 | head -6 ;;
eval_pixels) # the pixel mode's cold evaluation (both cameras rendered every step): LIBERO-Spatial
  # and -Goal (the 20-task target), then every built suite
  TAILN=12 run eval_pixels20 300 python bench/eval.py --episodes 50 --suites spatial,goal \
      --set model.observation=pixels --compile_cache /tmp/fq/xla_eval_pix20
  TAILN=14 run eval_pixels 300 python bench/eval.py --episodes 50 \
      --set model.observation=pixels --compile_cache /tmp/fq/xla_eval_pix ;;
perturb) # the robustness levels for one (untrained, state) policy: every family and level, cold
  TAILN=30 run perturb 500 python bench/eval.py --episodes 50 --perturb all \
      --compile_cache /tmp/fq/xla_perturb ;;
step_pixels) # the pixel mode's train step against the state mode's at batch 256
  TAILN=8 run step_state 150 python bench/train_step.py --batch 256 --variants freqfm --passes 2
  TAILN=8 run step_pixels 200 python bench/train_step.py --batch 256 --variants freqfm --passes 2 \
      --set model.observation=pixels ;;
eval_cold_none) TAILN=10 run "$job" 200 \
    python bench/eval.py --episodes 50 --compile_cache /tmp/fq/xla_eval_none --option none ;;
data) # the 2000-demonstration dataset of the four suites (their nine scenes in threads): expert
  # success per task before filtering, per-scene and total wall time
  TAILN=48 run data 450 python -c "import sys, runpy; sys.path.insert(0, '.'); \
import bench.jax_compat; runpy.run_module('freqfm_jax.data.generate', run_name='__main__')" \
    --data_dir /tmp/fq/data --demos_per_task 50
  find /tmp/fq/data \( -name expert_success.json -o -name quality.json \) -exec cp {} "$OUT/" \; ;;
experts) TAILN=30 run experts 200 python bench/experts.py --seeds "${SEEDS:-50}" ;;
compile_opts) # XLA options for the evaluation program: compile saving vs run time, 500 episodes
  # (COMPILE_OPTS: settings separated by spaces, a setting's options joined by "+"; none: none)
  for opts in ${COMPILE_OPTS:-none xla_gpu_autotune_level=0 xla_llvm_disable_expensive_passes=true}; do
    opt_args --option "$opts"
    TAILN=9 run "compile_eval_${opts//[=+]/_}" 150 python bench/compile.py --program eval \
        --scene kitchen_goal --envs 500 --top 6 --run "${args[@]}"
  done ;;
env) # every scene at 4096 envs, their programs compiled at once
  TAILN=14 run env 300 python bench/env.py --envs 4096 --steps 30 ;;
env_opts|experts_opts) # MuJoCo solver options (ENV_OPTS as COMPILE_OPTS; default none and
  # jacobian=1): env throughput at 4096 envs on kitchen_table, or the experts' success
  for opts in ${ENV_OPTS:-none jacobian=1}; do
    opt_args --opt "$opts"
    if [ "$job" = env_opts ]; then XLA_FLAGS="${XLA_FLAGS:-}$xlaflags" TAILN=5 run "env_${opts//[=+]/_}" 120 \
        python bench/env.py --envs 4096 --steps 30 --scenes kitchen_table "${args[@]}"
    else XLA_FLAGS="${XLA_FLAGS:-}$xlaflags" TAILN=24 run "experts_${opts//[=+]/_}" 150 python bench/experts.py \
        --seeds 16 "${args[@]}"
    fi
  done ;;
render) # the JAX ray caster's frames/s, both cameras at 128 x 128, with and without the shadow ray,
  # culled (the default) and not; then culled with 4 x 4 tiles (its limits hold too: --limits)
  TAILN=16 run render 300 python bench/render.py --envs 256 1024 --shadow-lights 0 1
  TAILN=6 run render_tile4 150 python bench/render.py --envs 1024 --shadow-lights 0 1 \
    --cull on --tile 4 ;;
env1024) TAILN=8 run env1024 140 python bench/env.py --envs 1024 --steps 30 ;;
profile_env) TAILN=40 run profile_env 150 python bench/profile_env.py --envs 4096 ;;
step) TAILN=8 run step_k1 100 python bench/train_step.py --batch 256 --variants freqfm \
    --passes 2 --steps_per_call 1
  TAILN=8 run step_k10 100 python bench/train_step.py --batch 256 --variants freqfm \
    --passes 2 --steps_per_call 10 ;;
scaling) # data-parallel (then fsdp) over 1, 2, 4, ... of the machine's GPUs at a fixed
  # per-device batch (32: 8 GPUs make the config's 256)
  counts=1; c=2; while [ $c -le "$(nvidia-smi -L | wc -l)" ]; do counts="$counts,$c"; c=$((c * 2)); done
  TAILN=10 run scaling 300 python bench/train_step.py --variants freqfm --passes 1 \
      --devices "$counts" --per_device_batch 32
  TAILN=10 run scaling_fsdp 200 python bench/train_step.py --variants freqfm --passes 1 \
      --devices "$counts" --per_device_batch 32 --fsdp ;;
loss_match) # configs/libero.py on all GPUs against one at the same global batch (the
  # dataset first: JOBS="data loss_match" on a fresh machine)
  rm -rf /tmp/fq/loss_match
  TAILN=20 run loss_match 500 python bench/loss_match.py --out /tmp/fq/loss_match --steps 500 \
      --set data.dir=/tmp/fq/data
  cp /tmp/fq/loss_match/loss_match.png /tmp/fq/loss_match/loss_match.json "$OUT/" 2>/dev/null ;;
repro|repro_processes) # run-to-run spread with and without XLA's deterministic ops
  # (bench/repro.py): the scripted experts, or the bundle at REPRO_BUNDLE (a dir on this machine,
  # e.g. an export a paper job left under /tmp/fq/paper/runs); REPRO_ARGS adds options (e.g.
  # "--runs 2 --suites spatial"). repro calls the same executables again in one process;
  # repro_processes runs each evaluation in a fresh process with an empty compilation cache.
  policy=(--expert); [ -n "${REPRO_BUNDLE:-}" ] && policy=(--bundle "$REPRO_BUNDLE")
  mode=(); [ "$job" = repro_processes ] && mode=(--processes)
  # shellcheck disable=SC2086
  TAILN=24 run "$job" 560 python bench/repro.py "${policy[@]}" "${mode[@]}" $REPRO_ARGS ;;
repro_replicas) # does an episode's outcome depend on its place in the batch? A study policy's
  # own guidance 3 times side by side (as the validation sweep runs its points), on a warm
  # study machine (REPRO_BUNDLE: another export)
  bundle=${REPRO_BUNDLE:-$(ls -d /tmp/fq/paper_*/runs/freqfm_*/export 2>/dev/null | head -1)}
  [ -n "$bundle" ] || { echo "repro_replicas: no FreqFM export under /tmp/fq/paper_* yet"
                        continue; }
  # shellcheck disable=SC2086
  TAILN=24 run repro_replicas 300 python bench/repro.py --bundle "$bundle" --replicas 3 --runs 2 \
      --settings on --episodes 20 --tasks 0,10,20,30 $REPRO_ARGS ;;
*) echo "unknown job $job" ;;
esac; done
ls -la "$OUT"
