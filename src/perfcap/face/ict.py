"""The ICT-FaceKit head (``../shared/data/face/ict-facekit``): its neutral mesh and 53 expression blend
shapes (ARKit-like names, ICT spelling: ``mouthSmile_L``), in centimetres, Y up, +Z towards the viewer.

Only the parts a face rig shows are kept (face, mouth socket, gums, teeth); the eyes, the back of the head and
the identity shapes are left out.
"""

from __future__ import annotations

import numpy as np

from perfcap.config import shared_path

RANGES = {"face": (0, 9409), "mouth_socket": (11248, 13294), "gums": (14062, 17039), "teeth": (17039, 21451)}
COLORS = {"face": (150, 175, 215), "mouth_socket": (40, 30, 60), "gums": (90, 90, 170), "teeth": (225, 230, 230)}


class FaceModel:
    """ICT-FaceKit neutral + expression deltas, restricted to the rendered parts."""

    def __init__(self) -> None:
        z = np.load(shared_path("data", "face", "ict-facekit", "ict_facekit.npz"))
        self.neutral = z["neutral"].astype(np.float32)
        self.names = [str(n) for n in z["expression_names"]]
        self.deltas = z["expression_deltas"].astype(np.float32)
        tri = z["triangles"]
        keep, color = [], []
        for part, (a, b) in RANGES.items():
            m = (tri >= a).all(1) & (tri < b).all(1)
            keep.append(tri[m])
            color += [COLORS[part]] * int(m.sum())
        self.tri = np.concatenate(keep)
        self.color = np.array(color, np.float32)

    def vertices(self, weights: dict[str, float]) -> np.ndarray:
        v = self.neutral.copy()
        for n, w in weights.items():
            if n in self.names and w != 0:
                v += w * self.deltas[self.names.index(n)]
        return v

    def compact(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The kept parts alone: vertices ``[V, 3]`` cm, triangles ``[T, 3]`` into them, and the expression
        deltas ``[53, V, 3]`` cm (in :attr:`names` order)."""
        used, tri = np.unique(self.tri, return_inverse=True)
        return self.neutral[used], tri.reshape(-1, 3), self.deltas[:, used]
