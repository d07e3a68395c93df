#!/usr/bin/env bash
# The campaign behind docs/results.md's "Tables under the frozen recipe": one
# `paper_tables.py --tables T --seeds S` call at a time, the headline comparison first, whole
# tables before the next. Every stage resumes and a finished one is skipped, so the script is
# rerun, not edited, after an interruption. Checkpoints go to OUT (git-ignored); the scores
# with their per-episode records, training summaries, stage log and tables are copied to
# ARCHIVE after every job, the folder to commit: `paper_tables.py --out ARCHIVE --tables-only`
# rewrites the tables from it alone.
#
#   DATASET=datasets/build/standard.h5 OUT=runs/paper ARCHIVE=experiments/results/paper \
#       experiments/campaign.sh [STAGE ...]      # default: every stage, in this order
set -euo pipefail
cd "$(dirname "$0")/.."
DATASET=${DATASET:-datasets/build/standard.h5}
OUT=${OUT:-runs/paper}
ARCHIVE=${ARCHIVE:-experiments/results/paper}

run() { python experiments/paper_tables.py --dataset "$DATASET" --out "$OUT" --archive "$ARCHIVE" "$@"; }

stage() {
    case "$1" in
        main) run --tables main --seeds 0 1 2 ;;                 # Table 1
        components) run --tables components --seeds 0 1 2 ;;    # Table 3
        others-s0) run --tables seq_len graph pretraining --seeds 0 ;;
        others-s12) run --tables seq_len graph pretraining --seeds 1 2 ;;
        switches) run --tables switches --seeds 0 1 2 ;;        # scored on val: the recipe's choices
        *) echo "campaign.sh: unknown stage '$1' (main, components, others-s0, others-s12, switches)" >&2; exit 2 ;;
    esac
}

if [ "$#" -eq 0 ]; then set -- main components others-s0 others-s12 switches; fi
for s in "$@"; do stage "$s"; done
