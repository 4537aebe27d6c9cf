#!/usr/bin/env bash
# One GPU call for issue 41: the stages named on the command line, in that order, each under its
# own timeout (seconds, overridable: PROFILE_S=... RECIPE_S=...), all writing under $OUT as they go.
#
#   bash benchmarks/gpu_run.sh profile render    # device call 1 (carry: .wheels), ~6.5 min
#   bash benchmarks/gpu_run.sh recipe            # device call 2 (carry: .wheels), ~9 min (one call is <= 10 min)
#   QUICK=1 OUT=/tmp/g bash benchmarks/gpu_run.sh profile recipe render   # CPU rehearsal, tiny sizes
#
# Stages:
#   profile  benchmarks/gpu_sim_profile.py: the control step by stage (render, IK, success, control,
#            physics variants checked by expert success + MJX vs MuJoCo C, the one rollout program),
#            N 4096 1024, 64 and 128 px                           -> $OUT/gpu_sim_profile.json (+ .log)
#   recipe   benchmarks/gpu_recipe.py (extra arguments in RECIPE_ARGS): collect on MJX, train `small` from device-resident memory, evaluate 600
#            episodes on MJX in one program, train-step steps/s and bf16 fraction -> $OUT/recipe.json
#   physics  benchmarks/gpu_sim_profile.py --stages physics: the physics variants alone (solver and
#            line-search iterations, substeps, contact pairs), each timed at N=4096 and checked by
#            the expert's success and MJX vs MuJoCo C (PHYSICS_S, 3x the stage's own budget)
#   render   benchmarks/sim.py --stages render: the CPU renderer (new vs prev vs mjx.ray), one core
#                                                                  -> $OUT/sim_render.json
# The persistent XLA cache lives in the repo's .xla_cache (git-ignored) unless EVLA_JAX_CACHE says
# otherwise: a second stage reuses the first's compiles, and it comes back as $OUT/xla_cache.tgz
# (when under 28 MB: with the 34 MB of wheels, a carry holds 64 MiB) so that the next call can carry it (run's carry: [".wheels", ".xla_cache"],
# after `mkdir -p .xla_cache && tar -xzf <files_at>/xla_cache.tgz -C .xla_cache` here). Its entries
# are keyed by the program, the jax version and the card, so a changed program simply misses.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu_run_out}; mkdir -p "$OUT"
QUICK=${QUICK:-0}
if [ "$QUICK" = 1 ]; then
  export JAX_PLATFORMS=cpu; Q=--quick; P=cpu
  PROFILE_S=${PROFILE_S:-170}; RECIPE_S=${RECIPE_S:-400}; RENDER_S=${RENDER_S:-170}; PHYSICS_S=${PHYSICS_S:-170}
else
  source benchmarks/gpu_setup.sh
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
  Q=; P=gpu
  PROFILE_S=${PROFILE_S:-330}; RECIPE_S=${RECIPE_S:-540}; RENDER_S=${RENDER_S:-90}; PHYSICS_S=${PHYSICS_S:-320}
  export EVLA_JAX_CACHE=${EVLA_JAX_CACHE:-$PWD/.xla_cache}
  mkdir -p "$EVLA_JAX_CACHE"; echo "xla cache $EVLA_JAX_CACHE: $(find "$EVLA_JAX_CACHE" -type f | wc -l) entries carried"
fi
export PYTHONUNBUFFERED=1
FILTER='warp|FutureWarning|DeprecationWarning|warnings.warn|^\{'
[ $# -gt 0 ] || set -- profile render
for st in "$@"; do
  t0=$SECONDS
  case $st in
    profile) lim=$PROFILE_S; cmd=(python benchmarks/gpu_sim_profile.py --platform $P $Q --out "$OUT/gpu_sim_profile.json");;
    recipe)  lim=$RECIPE_S;  cmd=(python benchmarks/gpu_recipe.py --platform $P $Q --out "$OUT/recipe.json" --work /tmp/evla_recipe ${RECIPE_ARGS:-});;
    physics) lim=$PHYSICS_S; cmd=(python benchmarks/gpu_sim_profile.py --platform $P $Q --stages physics --budget_scale 3 --out "$OUT/gpu_sim_physics.json");;
    render)  lim=$RENDER_S;  cmd=(python benchmarks/sim.py --platform $P --stages render --sizes 64 128 --out "$OUT/sim_render.json");;
    *) echo "unknown stage $st: use profile, recipe, physics, render"; continue;;
  esac
  echo "== $st (limit ${lim}s, t=${SECONDS}s): ${cmd[*]}"
  timeout -k 10 "$lim" "${cmd[@]}" > "$OUT/$st.log" 2>&1
  rc=$?
  grep -Ev "$FILTER" "$OUT/$st.log" | tail -22
  echo "== $st: rc=$rc (124 = its limit) in $((SECONDS - t0))s"
done
if [ "$QUICK" != 1 ] && [ -d "$EVLA_JAX_CACHE" ]; then
  size=$(du -sm "$EVLA_JAX_CACHE" | cut -f1)
  if [ "$size" -le 28 ]; then tar -czf "$OUT/xla_cache.tgz" -C "$EVLA_JAX_CACHE" .; fi
  echo "xla_cache: ${size} MB ($([ "$size" -le 28 ] && echo "returned as \$OUT/xla_cache.tgz" || echo "too big to return"))"
fi
echo "== total ${SECONDS}s"
