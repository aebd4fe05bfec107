#!/usr/bin/env bash
# Reproduce every figure of the paper with its experiment's default (paper-scale) config:
# each run writes results/<fig>/ (CSV, PNG, TensorBoard, done.json), then its PNGs are copied
# to docs/img/. The notebooks (notebooks/<fig>.ipynb) read results/<fig> by default.
#
#   docs/make_figures.sh                        # all figures, one after the other, under `nice`
#   FIGURES="fig3 fig9" docs/make_figures.sh    # some of them
#   docs/make_figures.sh matcher=faiss_flat     # extra overrides go to every run (device=cuda, ...)
#   FORCE=1 docs/make_figures.sh                # rerun figures whose results/<fig>/done.json exists
#   DRY_RUN=1 docs/make_figures.sh              # print the commands only
#
# Environment: LAZYQ (the app; default .venv/bin/lazyq when present, else lazyq), RESULTS
# (default results), IMG (default docs/img). fig4 (exact self-joins up to 200,000 entries) and
# the robots x radius sweeps (fig6_8, fig11) are the long ones.
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ -z "${LAZYQ:-}" ]]; then
  if [[ -x .venv/bin/lazyq ]]; then LAZYQ=.venv/bin/lazyq; else LAZYQ=lazyq; fi
fi
RESULTS=${RESULTS:-results}
IMG=${IMG:-docs/img}
FIGURES=${FIGURES:-"fig2 fig3 fig4 fig6_8 fig9 fig10 fig11"}

run() {
  echo "+ $*"
  if [[ -z "${DRY_RUN:-}" ]]; then "$@"; fi
}

[[ -n "${DRY_RUN:-}" ]] || mkdir -p "$IMG"
for fig in $FIGURES; do
  out="$RESULTS/$fig"
  if [[ -f "$out/done.json" && -z "${FORCE:-}" ]]; then
    echo "== $fig: $out/done.json exists, not rerun (FORCE=1 reruns)"
  else
    echo "== $fig -> $out"
    start=$SECONDS
    run nice -n 10 "$LAZYQ" "experiment=$fig" "hydra.run.dir=$out" "$@"
    echo "== $fig done in $((SECONDS - start)) s"
  fi
  pngs=("$out/$fig.png")
  # fig6_8 and fig11 also draw 3-d surfaces next to their heat maps.
  if [[ $fig == fig6_8 || $fig == fig11 ]]; then pngs+=("$out/${fig}_surfaces.png"); fi
  for png in "${pngs[@]}"; do run cp "$png" "$IMG/"; done
done
