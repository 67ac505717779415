#!/usr/bin/env bash
# The implicit solver's linear-solver settings and remaining designs, measured side by side
# with `pnetsim bench implicit` (tables in bench/README.md, "Linear solver settings"):
#   1. GAMG smoothers and CG tolerance (the old Chebyshev/Jacobi smoother, the defaults, and
#      inexact-Newton/aggregation variants) on metal2d (energy = "condensed"), sand2d and
#      snow2d (energy = "elastic");
#   2. quasi-Newton as in HOT (L-BFGS, history 8, initial Hessian one GAMG V-cycle);
#   3. the regularizer mu_s = mu, mu/4, mu/16 on sand2d and snow2d;
#   4. keeping the Hessian and GAMG for a whole step where the F0 loop runs;
#   5. the linear solve's work per Newton step: smoother iterations and CG tolerance.
#   6. the Newton matrix matrix-free (Jacobi-CG) or assembled (GAMG, Jacobi) per implicit CFL.
# Usage: bash bench/implicit_designs.sh   (STEPS=N to time N steps per case, default 6;
#        SECTIONS="4 5" to run only those sections)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-6}
SECTIONS=${SECTIONS:-1 2 3 4 5 6}
want() { [[ " $SECTIONS " == *" $1 "* ]]; }
run() {
  local title=$1
  shift
  echo "### $title"
  .venv/bin/pnetsim bench implicit --steps "$STEPS" "$@" | grep -v '^$'
}
if want 1; then
  for opts in "-mg_levels_ksp_type chebyshev -mg_levels_pc_type jacobi" "" "-ksp_rtol 1e-2" \
    "-ksp_rtol 1e-2 -pc_gamg_agg_nsmooths 0" "-ksp_rtol 1e-2 -pc_gamg_reuse_interpolation"; do
    # shellcheck disable=SC2086
    run "options: ${opts:-(defaults)}" --cases metal2d --energy condensed $opts
    # shellcheck disable=SC2086
    run "options: ${opts:-(defaults)}" --cases sand2d,snow2d --energy elastic $opts
  done
fi
if want 2; then
  QN="-snes_type qn -snes_qn_type lbfgs -snes_qn_m 8 -snes_qn_scale_type jacobian -ksp_type preonly"
  # shellcheck disable=SC2086
  run "HOT-style L-BFGS: $QN" --cases metal2d --energy condensed $QN
  # shellcheck disable=SC2086
  run "HOT-style L-BFGS, F0 loop around full solves: $QN" --cases sand2d,snow2d --energy elastic \
    --set nesting=solve $QN
fi
if want 3; then
  for f in 1 0.25 0.0625; do
    run "mu_s = $f mu" --cases sand2d,snow2d --energy elastic --set "mu_s=$f"
  done
fi
# 4. The Hessian and GAMG kept for the whole step while the F0 loop runs (now the default there).
if want 4; then
  for opts in "-pnetsim_jacobian_per_step false" "-pnetsim_jacobian_per_step true"; do
    # shellcheck disable=SC2086
    run "options: $opts" --cases sand2d,snow2d --energy elastic $opts
    # shellcheck disable=SC2086
    run "options: $opts" --cases metal2d --energy elastic $opts
  done
fi
# 5. Work per Newton step: one smoothing iteration per level instead of two, looser CG.
if want 5; then
  for opts in "" "-mg_levels_ksp_max_it 1" "-ksp_rtol 5e-2" "-ksp_rtol 1e-1" \
    "-ksp_rtol 1e-1 -mg_levels_ksp_max_it 1"; do
    # shellcheck disable=SC2086
    run "options: ${opts:-(defaults)}" --cases sand2d,snow2d --energy elastic $opts
    # shellcheck disable=SC2086
    run "options: ${opts:-(defaults)}" --cases metal2d --energy condensed $opts
  done
fi
# 6. The Newton matrix applied matrix-free with Jacobi-CG, against assembled with GAMG and
#    assembled with Jacobi, on every 2D deck case (the implicit CFL number, column cfl, picks
#    the default); 3D with STEPS3D steps.
if want 6; then
  for opts in "-pnetsim_matrix_free false" "-pnetsim_matrix_free false -pc_type jacobi" \
    "-pnetsim_matrix_free true"; do
    # shellcheck disable=SC2086
    run "options: $opts" --cases sand2d,snow2d,snow2d_impact --energy elastic $opts
    # shellcheck disable=SC2086
    run "options: $opts" --cases metal2d --energy condensed $opts
    # shellcheck disable=SC2086
    STEPS=${STEPS3D:-3} run "options: $opts" --cases sand3d,snow3d,metal3d --energy elastic $opts
  done
fi
