#!/usr/bin/env bash
# GPU kit: run the serving and simulator benchmarks on a bare device from a copy of the repo.
#
#   bash .gpu_assets/run_kit.sh                 # setup, then: sim, serving (pi05, franka_umi)
#   KIT_BENCHES="serving" bash .gpu_assets/run_kit.sh
#   KIT_TARGETS="franka_umi franka_hand" bash .gpu_assets/run_kit.sh
#
# Needs, carried with the repo: .whl (cp312 wheels, installed --no-deps to $SITE), .gl
# (libglvnd/libEGL debs, unpacked only if the device has no libEGL.so.1), .gpu_assets (minimal
# copies of the asset packages rtbdata / airo_models / robosuite_models / i2rt, as assets.tar.xz). Built by
# docs/gpu/build_kit.sh; cv2 and orbax-checkpoint are the device image's own.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PY:-/opt/torch/.venv/bin/python3}
[ -x "$PY" ] || PY=$(command -v python3)
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
KIT_BENCHES=${KIT_BENCHES:-"sim serving"}
KIT_WHL=${KIT_WHL:-.whl}      # local tests: a folder of cp311 wheels
SITE=${KIT_SITE:-/tmp/site}
KIT_TARGETS=${KIT_TARGETS:-"franka_umi"}
KIT_ITERS=${KIT_ITERS:-30}
KIT_RETARGET_DEVICES=${KIT_RETARGET_DEVICES:-"default cpu"}  # bench_serving once per entry: JAX's default device (the GPU) / the host
KIT_SIM_STEPS=${KIT_SIM_STEPS:-200}
KIT_SERVING_TIMEOUT=${KIT_SERVING_TIMEOUT:-270}  # per bench_serving run (session 16's pi05 run: ~105 s)
KIT_SIM_TIMEOUT=${KIT_SIM_TIMEOUT:-150}

log() { echo "== [kit $(date -u +%H:%M:%S)] $*"; }

setup_gl() {
  if ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1 '; then
    log "libEGL.so.1 present on the device; .gl not unpacked"
  elif [ -w / ]; then
    for f in .gl/*.deb; do dpkg -x "$f" / ; done
    ldconfig
    log "unpacked .gl/*.deb into /"
  else
    mkdir -p /tmp/gl && for f in .gl/*.deb; do dpkg -x "$f" /tmp/gl; done
    export LD_LIBRARY_PATH=/tmp/gl/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
    log "unpacked .gl/*.deb into /tmp/gl (not root)"
  fi
  local d found=""
  for d in /usr/share/glvnd/egl_vendor.d /etc/glvnd/egl_vendor.d; do
    ls "$d"/*.json >/dev/null 2>&1 && found="$d"
  done
  if [ -z "$found" ]; then
    if [ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ]; then
      export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
    elif ldconfig -p 2>/dev/null | grep -q libEGL_nvidia.so.0; then
      echo '{"file_format_version":"1.0.0","ICD":{"library_path":"libEGL_nvidia.so.0"}}' > /tmp/10_nvidia.json
      export __EGL_VENDOR_LIBRARY_FILENAMES=/tmp/10_nvidia.json
    fi
  fi
  log "EGL vendor files: ${found:-none in /usr/share or /etc} ${__EGL_VENDOR_LIBRARY_FILENAMES:-}"
  ldconfig -p 2>/dev/null | grep -E 'libEGL|libOpenGL|libGLX_nvidia|libEGL_nvidia|libnvidia-egl' | sed 's/^/   /'
}

setup_python() {
  rm -rf $SITE
  if "$PY" -m pip --version >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target $SITE "$KIT_WHL"/*.whl || return 1
  else  # no pip in that interpreter: a wheel is a zip; unpack it (no scripts needed here)
    "$PY" -c "import sys, zipfile; [zipfile.ZipFile(w).extractall(sys.argv[1]) for w in sys.argv[2:]]" "$SITE" "$KIT_WHL"/*.whl || return 1
  fi
  rm -rf /tmp/kit_assets && mkdir -p /tmp/kit_assets && tar -xJf .gpu_assets/assets.tar.xz -C /tmp/kit_assets || return 1
  export PYTHONPATH=$SITE:/tmp/kit_assets:$ROOT  # cv2 and orbax: the device image's own
  local m  # a carried wheel built for another jax than the image's (seen 2026-12-22: flax 0.12.8 on jax 0.11.2): use the image's
  for m in flax optax; do
    local probe="import $m"; [ "$m" = flax ] && probe="from flax import nnx"
    if ! "$PY" -c "$probe" >/dev/null 2>&1; then
      rm -rf "$SITE/$m" "$SITE/$m"-*.dist-info
      log "carried $m does not import with the image's jax: removed, the image's own is used"
    fi
  done
  "$PY" - <<'EOF'
import importlib, importlib.util, os, sys
print("python", sys.version.split()[0], sys.executable)
for m in ("numpy", "scipy", "jax", "jaxlib", "mujoco", "flax", "optax", "trimesh", "websockets", "openpi_client", "PIL",
          "sentencepiece", "cv2", "orbax.checkpoint", "can", "pydantic", "crcmod", "wrapt", "cffi"):
    try:
        mod = importlib.import_module(m)
        print(f"  {m:16s} {str(getattr(mod, '__version__', '?')):24s} {os.path.dirname(str(getattr(mod, '__file__', None)))}")
    except Exception as e:  # report every missing one, then the benchmarks fail where they need it
        print(f"  {m:16s} MISSING: {type(e).__name__}: {e}")
import jax
print("jax devices", jax.devices())
root = "/tmp/kit_assets"
for p in ("rtbdata", "airo_models", "robosuite_models", "i2rt"):
    loc = list(importlib.util.find_spec(p).submodule_search_locations)[0]
    assert loc.startswith(root), (p, loc)
    print("asset package", p, "->", loc)
try:  # the YAM's description (cloak_jax.robots.compose): i2rt's import chain, the kit's weakest link
    from i2rt.robots.utils import combine_arm_and_gripper_xml  # noqa: F401
    print("  i2rt.robots.utils imports (the YAM can be built)")
except Exception as e:
    print(f"  i2rt.robots.utils MISSING: {type(e).__name__}: {e} (add its wheel to docs/gpu/kit_wheels.txt)")
EOF
}

bench_sim() {
  if [ ! -f experiments/bench_sim.py ]; then log "experiments/bench_sim.py not in this tree (sim branch not merged): skipped"; return 0; fi
  log "bench_sim (all four; yam from the kit's minimal i2rt copy)"
  timeout "$KIT_SIM_TIMEOUT" "$PY" experiments/bench_sim.py --embodiments franka_robotiq franka_umi franka_hand yam \
    --steps "$KIT_SIM_STEPS"
}

bench_serving() {  # KIT_SERVING_ARGS: '|'-separated argument sets, one run each ("|--no-chain": chained, then unchained)
  local t rc=0 d a dev variants
  IFS='|' read -ra variants <<< "${KIT_SERVING_ARGS:-}"
  [ "${#variants[@]}" -eq 0 ] && variants=("")
  for t in $KIT_TARGETS; do
    for d in $KIT_RETARGET_DEVICES; do
      for a in "${variants[@]}"; do
        dev=(); [ "$d" != default ] && dev=(--retarget-device "$d")
        log "bench_serving --model pi05 --target $t --iters $KIT_ITERS ${dev[*]} $a"
        # shellcheck disable=SC2086  # $a: extra bench_serving.py arguments, e.g. --no-chain
        # one persistent compile cache across the runs: a later variant recompiles only what differs (src2trg);
        # bench_serving reports its first (compiling) request apart, so the medians do not change
        JAX_COMPILATION_CACHE_DIR=${KIT_JAX_CACHE:-/tmp/kit_jax_cache} JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
          timeout "$KIT_SERVING_TIMEOUT" "$PY" experiments/bench_serving.py --model pi05 --target "$t" --iters "$KIT_ITERS" \
          ${dev[@]+"${dev[@]}"} $a || rc=$?
      done
    done
  done
  return $rc
}

bench_table() {  # issue 21: the whole 4 x 4 x 12 table for an untrained policy on this machine (16 cores + GPU)
  # KIT_TABLE_MODEL: its model config (debug: the CPU table's policy; tiny: the issue's goal), trained 2 steps
  local model=${KIT_TABLE_MODEL:-debug} run
  local left=${KIT_TABLE_TIMEOUT:-420} t0=$SECONDS
  run=out/train/table_$model
  if [ -n "${KIT_DEADLINE_S:-}" ]; then left=$((KIT_DEADLINE_S - SECONDS - 10)); fi
  [ "$left" -lt 120 ] && { log "no time left for the table ($left s)"; return 1; }
  if ls -d $run/[0-9]* >/dev/null 2>&1; then log "$run present: kept"; else
    log "train debug_cloak --model $model for 2 steps (the fixture)"
    JAX_PLATFORMS=cpu timeout 240 "$PY" experiments/train.py --config debug_cloak --model "$model" --num-train-steps 2 \
      --checkpoint-dir $run --overwrite --no-progress 2>&1 | tail -2
    ls -d $run/[0-9]* >/dev/null 2>&1 || { log "no $run checkpoint"; return 1; }
  fi
  left=$((left - (SECONDS - t0)))
  log "evaluate it: 4 x 4 x 12, --workers ${KIT_TABLE_WORKERS:-16} --batch ${KIT_TABLE_BATCH:-12}, JAX on ${KIT_TABLE_PLATFORM:-cuda}, $left s"
  XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=${KIT_TABLE_PLATFORM:-cuda} timeout "$left" "$PY" \
    experiments/evaluate.py --run $run --out out/eval/table_$model --overwrite \
    --workers "${KIT_TABLE_WORKERS:-16}" --batch "${KIT_TABLE_BATCH:-12}" --no-filmstrips ${KIT_TABLE_ARGS:-} 2>&1 | grep -v "evaluate table_$model:" | tail -30
  local rc=${PIPESTATUS[0]}
  log "table: $(wc -l < out/eval/table_$model/results.jsonl 2>/dev/null) trials written (rc $rc)"
  cp out/eval/table_$model/results.jsonl "$OUT/table_$model.jsonl" 2>/dev/null
  return "$rc"
}

# ---- Table 1 in simulation (issue 22): data -> frame cache -> train (variants side by side) -> eval
KIT_DEMOS=${KIT_DEMOS:-150}            # demonstrations per task
KIT_DATA_SEED=${KIT_DATA_SEED:-0}      # make_dataset --seed (1: the CPU generalization test's out/data/gen1200)
KIT_DATA=${KIT_DATA:-out/data/sim_tasks}
KIT_VARIANTS=${KIT_VARIANTS:-"cloak nomask"}
KIT_TRAIN_S=${KIT_TRAIN_S:-200}        # wall seconds of training in this call (killed after; resumed next call)
KIT_TRAIN_ARGS=${KIT_TRAIN_ARGS:-}     # extra train.py arguments (e.g. --num-train-steps 8000)
KIT_EVAL_ARGS=${KIT_EVAL_ARGS:-"--embodiments franka_robotiq --trials validation --first 4"}
KIT_EVAL_S=${KIT_EVAL_S:-240}
KIT_PLATFORM=${KIT_PLATFORM:-cuda}   # jax platform of training and evaluation

bench_trainstep() {  # the sim model's train step (toy frames: no dataset needed), cloak vs the mask-free step
  log "bench_train --model sim --batch 64"
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.9 JAX_PLATFORMS=$KIT_PLATFORM timeout "${KIT_TRAINSTEP_TIMEOUT:-150}" "$PY" \
    experiments/bench_train.py --model sim --batch 64 --steps 10 --variants ${KIT_TRAINSTEP_VARIANTS:-cloak nomask}
}

bench_data() {  # KIT_FRAME_CACHE=0: the dataset only (the generalization test reads first frames)
  if [ -f "$KIT_DATA/meta/info.json" ]; then log "dataset $KIT_DATA present (warm machine): kept"; else
    log "make_dataset --sim $KIT_DEMOS (JAX on the CPU in 16 worker processes)"
    JAX_PLATFORMS=cpu "$PY" experiments/make_dataset.py --sim "$KIT_DEMOS" --seed "$KIT_DATA_SEED" --out "$KIT_DATA" --workers 16 || return 1
  fi
  [ "${KIT_FRAME_CACHE:-1}" = 0 ] && { du -sh "$KIT_DATA"; return 0; }
  log "frame cache"
  JAX_PLATFORMS=cpu "$PY" - "$KIT_DATA" <<'PY' || return 1
import sys, time
from pathlib import Path
from cloak_jax.data import DataConfig, open_episodes
from cloak_jax.data.frame_cache import INDEX, FrameCache
root = Path(sys.argv[1]); t0 = time.perf_counter()
eps = open_episodes(DataConfig(root=str(root)))
print(eps.report.summary())
c = FrameCache.open(root / "frame_cache", eps) if (root / "frame_cache" / INDEX).is_file() else FrameCache.build(eps, root / "frame_cache")
print(f"frame cache: {c.index['frames']} frames x {len(c.index['cameras'])} cameras in {time.perf_counter() - t0:.1f} s")
PY
  du -sh "$KIT_DATA" "$KIT_DATA/frame_cache"
}

bench_generalize() {  # issue 22: does the image reading transfer to unseen scenes? images vs blank, side by side
  local m b
  for m in images blank; do
    b=""; [ "$m" = blank ] && b=--blank
    log "generalization test ($m): ${KIT_GEN_MODEL:-sim} model, ${KIT_GEN_STEPS:-2000} steps on $KIT_DATA's first frames"
    # shellcheck disable=SC2086
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 JAX_PLATFORMS=$KIT_PLATFORM timeout "${KIT_GEN_S:-420}" "$PY" \
      docs/sim/overfit_first_frames.py --data "$KIT_DATA" --out "out/overfit/gen_$m" --model "${KIT_GEN_MODEL:-sim}" \
      --batch-size "${KIT_GEN_BATCH:-64}" --learning-rate "${KIT_GEN_LR:-3e-4}" --steps "${KIT_GEN_STEPS:-2000}" \
      --episodes "${KIT_GEN_EPISODES:-0}" --own-prompts --held-out "${KIT_GEN_HELD_OUT:-64}" $b ${KIT_GEN_ARGS:-} \
      > "$OUT/gen_$m.log" 2>&1 < /dev/null &
  done
  wait
  for m in images blank; do tail -c 600 "$OUT/gen_$m.log" | tr '\r' '\n' | tail -2; done
}

SCENE_FILES=""
kit_scenes() {  # KIT_LOC_SCENES training scenes per task (seed 7) + KIT_LOC_HELD (128) held-out per task (seed 8),
  # rendered on the host's cores in chunks of KIT_LOC_CHUNK per task, each kept once written (a call cut short
  # resumes on a warm machine); sets SCENE_FILES; returns 1 if the deadline stopped it before the last chunk
  local n=${KIT_LOC_SCENES:-2500} c=${KIT_LOC_CHUNK:-500} first
  mkdir -p out/scenes
  for ((first = 0; first < n; first += c)); do
    [ -f "out/scenes/train_$first.npz" ] && continue
    if [ -n "${KIT_DEADLINE_S:-}" ] && [ $((KIT_DEADLINE_S - SECONDS)) -lt 150 ]; then
      log "deadline: scenes rendered up to $first per task; call again on the warm machine to go on"; return 1
    fi
    JAX_PLATFORMS=cpu "$PY" docs/sim/render_scenes.py --per-task $((first + c > n ? n - first : c)) --first "$first" \
      --seed 7 --workers 16 --out "out/scenes/train_$first.npz" 2>&1 | tail -1
  done
  SCENE_FILES=$(for ((first = 0; first < n; first += c)); do echo "out/scenes/train_$first.npz"; done)
  [ -f out/scenes/held.npz ] || JAX_PLATFORMS=cpu "$PY" docs/sim/render_scenes.py --per-task "${KIT_LOC_HELD:-128}" --seed 8 \
    --workers 16 --out out/scenes/held.npz 2>&1 | tail -1
}

bench_localize() {  # issue 22: does from-scratch perception transfer with more scenes? (docs/sim/localize_probe.py)
  # the probe on the GPU for each KIT_LOC_LIMITS prefix x KIT_LOC_VARIANTS ('|'-separated probe arguments)
  local lim v variants
  kit_scenes || return 0
  IFS='|' read -ra variants <<< "${KIT_LOC_VARIANTS:---camera exterior|--camera wrist}"
  for lim in ${KIT_LOC_LIMITS:-840 10000}; do
    for v in "${variants[@]}"; do
      log "localize_probe --train-limit $lim $v ${KIT_LOC_ARGS:-}"
      # shellcheck disable=SC2086
      JAX_PLATFORMS=$KIT_PLATFORM timeout "${KIT_LOC_S:-240}" "$PY" docs/sim/localize_probe.py \
        --train-scenes $SCENE_FILES --held-out-scenes out/scenes/held.npz --train-limit "$lim" $v \
        ${KIT_LOC_ARGS:-} 2>&1 | grep -v "probe:" | grep -E "held_out|train_samples|wall_s"
    done
  done
}

bench_vision() {  # issue 22: pre-train the policy's ViT on the rendered scenes (experiments/pretrain_vision.py),
  # for `train.py --init-vision out/vision/<model>_wrist.npz` (e.g. KIT_RUNS="sim_cloak_iv sim_cloak --init-vision ...")
  local m=${KIT_VISION_MODEL:-sim}
  kit_scenes || return 1
  local data_pid=""
  if [ "${KIT_VISION_DATA:-0}" = 1 ]; then  # the demonstrations (CPU) while the ViT trains (GPU)
    log "bench_data in the background (log: data.log)"
    bench_data > "$OUT/data.log" 2>&1 < /dev/null &
    data_pid=$!
  fi
  if [ -f "out/vision/${m}_wrist.npz" ]; then log "out/vision/${m}_wrist.npz present (warm machine): kept"; else
    log "pretrain_vision --model $m ${KIT_VISION_ARGS:-}"
    # shellcheck disable=SC2086
    JAX_PLATFORMS=$KIT_PLATFORM timeout "${KIT_VISION_S:-400}" "$PY" experiments/pretrain_vision.py --model "$m" \
      --train-scenes $SCENE_FILES --held-out-scenes out/scenes/held.npz --out "out/vision/${m}_wrist.npz" \
      --no-progress ${KIT_VISION_ARGS:-} 2>&1 | tail -22
    cp "out/vision/${m}_wrist.npz.json" "$OUT/vision_${m}_wrist.json" 2>/dev/null
  fi
  if [ -n "$data_pid" ]; then
    wait "$data_pid"; local rc=$?
    log "background bench_data finished (rc $rc):"; tr '\r' '\n' < "$OUT/data.log" | grep -v "frame/s\]" | tail -12
  fi
}

# KIT_RUNS: ';'-separated runs "name config [train.py args]", trained side by side, each in out/train/<name>
# (default: "sim_<v> sim_<v>" per KIT_VARIANTS entry). A sweep, e.g. with the data's split kept:
#   KIT_RUNS="sim_cloak sim_cloak; dbg_cloak debug_cloak --dataset-dir out/data/sim_tasks --no-make-fixture ..."
KIT_RUNS=${KIT_RUNS:-}
runs_list() {
  if [ -n "$KIT_RUNS" ]; then echo "$KIT_RUNS" | tr ';' '\n' | sed -e 's/^ *//' -e '/^$/d'
  else local v; for v in $KIT_VARIANTS; do echo "sim_$v sim_$v"; done; fi
}
run_names() { runs_list | awk '{print $1}'; }

bench_train() {
  local name config args n pids=()
  if [ -n "${KIT_DEADLINE_S:-}" ]; then  # whole-call budget: train until KIT_DEADLINE_S after the kit started
    local left=$((KIT_DEADLINE_S - SECONDS - 20))
    [ "$left" -lt "$KIT_TRAIN_S" ] && KIT_TRAIN_S=$left
    [ "$KIT_TRAIN_S" -lt 30 ] && { log "no time left to train ($KIT_TRAIN_S s)"; return 1; }
  fi
  n=$(runs_list | wc -l)
  local frac; frac=$(python3 -c "print(round(0.9 / $n, 2))")
  while read -r name config args; do
    local resume=""; [ -d "out/train/$name" ] && resume="--resume"
    log "train $name: --config $config $args $KIT_TRAIN_ARGS $resume (mem fraction $frac, $KIT_TRAIN_S s)"
    # shellcheck disable=SC2086  # word splitting of the argument strings is wanted
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac JAX_PLATFORMS=$KIT_PLATFORM timeout "$KIT_TRAIN_S" "$PY" experiments/train.py \
      --config "$config" --checkpoint-dir "out/train/$name" $resume --no-progress $args $KIT_TRAIN_ARGS \
      > "$OUT/train_$name.log" 2>&1 < /dev/null &
    pids+=($!)
  done < <(runs_list)
  for p in "${pids[@]}"; do wait "$p"; done
  for name in $(run_names); do
    log "$name: $(ls out/train/$name 2>/dev/null | tr '\n' ' ')"
    tail -3 "out/train/$name/metrics.jsonl" 2>/dev/null
    tail -2 "$OUT/train_$name.log"
  done
}

# KIT_EVAL_SETS: trial sets evaluated one after the other, each into out/eval/<run>_<set> with
# `--trials <set>` added to KIT_EVAL_ARGS (e.g. "validation test"); unset: one evaluation into
# out/eval/<run> with KIT_EVAL_ARGS alone. KIT_EVAL_RUNS: which runs (default: every run).
KIT_EVAL_SETS=${KIT_EVAL_SETS:-}
eval_dirs() { local name set; for name in ${KIT_EVAL_RUNS:-$(run_names)}; do
  if [ -z "$KIT_EVAL_SETS" ]; then echo "$name $name -"; else for set in $KIT_EVAL_SETS; do echo "$name ${name}_$set $set"; done; fi
done; }

bench_eval() {
  local name dir set extra
  while read -r name dir set; do
    extra=(); [ "$set" != - ] && extra=(--trials "$set")
    log "evaluate $name into out/eval/$dir: $KIT_EVAL_ARGS ${extra[*]}"
    # shellcheck disable=SC2086
    XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=$KIT_PLATFORM timeout "$KIT_EVAL_S" "$PY" experiments/evaluate.py --run "out/train/$name" \
      --out "out/eval/$dir" --overwrite $KIT_EVAL_ARGS ${extra[@]+"${extra[@]}"} 2>&1 | grep -v "it/s\]" | tail -25
    cat "out/eval/$dir/table.md" 2>/dev/null
  done < <(eval_dirs)
}

bench_probe() {  # how much each run's chunks depend on its images and state (docs/sim/open_loop_check.py)
  local name d=out/data/probe_s1 f
  [ -f "$d/meta/info.json" ] || JAX_PLATFORMS=cpu "$PY" experiments/make_dataset.py --sim 2 --seed 1 --out "$d" \
    --workers 8 2>&1 | tail -1
  for name in $(run_names); do
    local run="out/train/$name" flags=("" "--swap")
    JAX_PLATFORMS=cpu "$PY" -c "import sys; from cloak_jax.runs import read_run; sys.exit(read_run(sys.argv[1]).state_dropout > 0)" \
      "$run" 2>/dev/null || flags+=("--no-state" "--no-state --swap")  # a state_dropout run: also without its state
    for f in "${flags[@]}"; do
      log "open-loop probe $run $f"
      # shellcheck disable=SC2086
      XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_PLATFORMS=$KIT_PLATFORM timeout "${KIT_PROBE_S:-150}" "$PY" \
        docs/sim/open_loop_check.py --run "$run" --data "$d" --every 3 $f 2>&1 | grep -v Warn | tail -4
    done
  done
}

bench_pack() {  # what comes back: <= 8 files of <= 16 MiB (log.txt is the 1st)
  local name
  mkdir -p /tmp/pack && rm -rf /tmp/pack/*
  for name in $(run_names); do
    cp "out/train/$name/metrics.jsonl" "/tmp/pack/metrics_$name.jsonl" 2>/dev/null
    cp "out/train/$name/loss.png" "/tmp/pack/loss_$name.png" 2>/dev/null
    mv "$OUT/train_$name.log" /tmp/pack/ 2>/dev/null
  done
  local dir
  for dir in $(eval_dirs | awk '{print $2}'); do
    cp "out/eval/$dir/results.jsonl" "/tmp/pack/eval_$dir.jsonl" 2>/dev/null
    cp "out/eval/$dir/table.md" "/tmp/pack/eval_table_$dir.md" 2>/dev/null
    [ -d "out/eval/$dir/filmstrips" ] && cp -r "out/eval/$dir/filmstrips" "/tmp/pack/filmstrips_$dir"
  done
  tar -czf "$OUT/logs.tgz" -C /tmp/pack .
  if [ "${KIT_PACK_VISION:-0}" = 1 ]; then  # the pre-trained ViT(s) too (the sim's 6 x 192: ~11 MB, under 16 MiB)
    local f; for f in out/vision/*_wrist.npz; do [ -f "$f" ] && cp "$f" "$OUT/"; done
  fi
  if [ -n "${KIT_EXPORT:-}" ]; then  # evaluation weights: run.json + bf16 shards, one tar per run, split
    for name in ${KIT_EXPORT_RUNS:-$(run_names)}; do
      JAX_PLATFORMS=cpu "$PY" experiments/export_weights.py --run "out/train/$name" --out "out/export/$name" || continue
      tar -cf - -C out/export "$name" | split -b 15M -d - "$OUT/weights_$name.tar."
    done
  fi
  ls -la "$OUT"
}

log "setup on $(hostname); $(nvidia-smi -L 2>/dev/null | head -1)"
if [ -z "${KIT_LOCAL:-}" ]; then  # KIT_LOCAL=1: a dry run here, with the installed packages
  setup_gl
  setup_python || { log "python setup failed"; exit 1; }
fi
status=0
for b in $KIT_BENCHES; do
  "bench_$b" || { status=$?; log "bench_$b failed (rc $status)"; }
done
log "done (rc $status)"
exit $status
