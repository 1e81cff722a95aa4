"""``python -m perfcap.body.export CHECKPOINT OUT``: a training checkpoint to a shipped model file
(float16 weights, normalization, layout, skeleton, torso reference, distance ranges)."""

import sys

from perfcap.body.train import export_model

if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m perfcap.body.export CHECKPOINT OUT")
    out = export_model(sys.argv[1], sys.argv[2])
    print(f"wrote {out}")
