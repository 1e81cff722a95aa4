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

# iBUG 68-point landmarks: each point's mirror image (jaw, brows, nose, eyes, outer and inner lips)
FLIP68 = (list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30] + [35, 34, 33, 32, 31]
          + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40] + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
          + [64, 63, 62, 61, 60, 67, 66, 65])
SIDES = (("_L", "_R"), ("_R", "_L"), ("Left", "Right"), ("Right", "Left"))


def mirror_name(name: str) -> str:
    """The control of the other side (``eyeBlink_L`` -> ``eyeBlink_R``, ``jawLeft`` -> ``jawRight``)."""
    for a, b in SIDES:
        if name.endswith(a):
            return name[: -len(a)] + b
    return name


class FlipAverage(torch.nn.Module):
    """A :class:`perfcap.face.model.RigNet` whose every output is the mean of its reading of the crop and
    of the mirrored crop mapped back."""

    def __init__(self, net: torch.nn.Module, names: list[str]):
        super().__init__()
        self.net, self.cfg = net, net.cfg
        self.register_buffer("controls", torch.tensor([names.index(mirror_name(n)) for n in names]))
        self.register_buffer("points", torch.tensor(FLIP68))
        # S R S for S = diag(-1, 1, 1), on the two vectors of the 6D rotation (rows or columns alike)
        self.register_buffer("first", torch.tensor([1.0, -1.0, -1.0]))
        self.register_buffer("second", torch.tensor([-1.0, 1.0, 1.0]))
        self.register_buffer("x_mirror", torch.tensor([-1.0, 1.0]))

    def forward(self, x: torch.Tensor):
        p, logit, w, r = self.net(x)
        pm, logit_m, wm, rm = self.net(torch.flip(x, dims=[-1]))
        pm = pm[:, self.points] * self.x_mirror
        rm = torch.cat([rm[:, :3] * self.first, rm[:, 3:] * self.second], 1)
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
    assert sorted(FLIP68) == list(range(68))
    sys.exit(main())
