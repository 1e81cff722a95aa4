"""``python -m perfcap.body.export CHECKPOINT OUT [CONFIG_NET_CHECKPOINT [FIRST_PASS_MODEL]]``: a training
checkpoint to a shipped model file (float16 weights, normalization, layout, skeleton, torso reference,
distance ranges), with the configuration network and the first-pass solver it reads when given."""

import sys

from perfcap.body.train import export_model

if __name__ == "__main__":
    if len(sys.argv) not in (3, 4, 5):
        sys.exit("usage: python -m perfcap.body.export CHECKPOINT OUT [CONFIG_NET_CHECKPOINT [FIRST_PASS_MODEL]]")
    extra = sys.argv[3:] + [None, None]
    out = export_model(sys.argv[1], sys.argv[2], config_net=extra[0], first_pass=extra[1])
    print(f"wrote {out}")
