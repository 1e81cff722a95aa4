"""Diagnosis (issue 10): the rig CNN averaged with its reading of the mirrored crop (flip test-time averaging).

``.venv/bin/python scripts/face_flip_diagnosis.py base|flip RENDERS [N]``: ``perfcap face evaluate-rig`` on N
renders of the folder RENDERS (the validation renders, seed 100) and franck's video, the CNN path, with the
shipped model as it is (``base``) or wrapped so that every crop is read twice, as it is and mirrored, the
mirrored reading mapped back (landmarks mirrored and renumbered, left and right controls swapped, the
rotation mirrored: ``S R S`` with ``S = diag(-1, 1, 1)``) and the two averaged (``flip``). Not in the CLI:
it doubles the network's cost.
"""
import sys

import torch

import perfcap.face.rig as rig
import perfcap.face.rig_train as rig_train
from perfcap.face.labels import IBUG68_FLIP
from perfcap.face.rig_train import MIRROR_6D, MIRROR_X, mirror_controls


class FlipAverage(torch.nn.Module):
    """A :class:`perfcap.face.model.RigNet` whose every output is the mean of its reading of the crop and
    of the mirrored crop mapped back."""

    def __init__(self, net: torch.nn.Module, names: list[str]):
        super().__init__()
        self.net, self.cfg = net, net.cfg
        self.register_buffer("controls", torch.from_numpy(mirror_controls(names)))
        self.register_buffer("points", torch.tensor(IBUG68_FLIP))
        self.register_buffer("mirror_6d", torch.from_numpy(MIRROR_6D))
        self.register_buffer("x_mirror", torch.from_numpy(MIRROR_X))

    def forward(self, x: torch.Tensor):
        p, logit, w, r = self.net(x)
        pm, logit_m, wm, rm = self.net(torch.flip(x, dims=[-1]))
        pm = pm[:, self.points] * self.x_mirror
        rm = rm * self.mirror_6d
        return (p + pm) / 2, (logit + logit_m) / 2, (w + wm[:, self.controls]) / 2, (r + rm) / 2


def main() -> int:
    from perfcap.cli.main import main as cli

    if sys.argv[1] == "flip":
        load = rig_train.load_rig

        def load_flipped(path):
            net, pkg = load(path)
            return FlipAverage(net, [str(n) for n in pkg["meta"]["names"]]).eval(), pkg

        rig_train.load_rig = rig.load_rig = load_flipped
    return cli(["face", "evaluate-rig", "--renders", sys.argv[2], "--methods", "cnn", "--clips", "none",
                "--no-photos", "--limit", sys.argv[3] if len(sys.argv) > 3 else "300"])


if __name__ == "__main__":
    sys.exit(main())
