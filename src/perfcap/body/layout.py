"""Marker layouts: which joints each marker is skinned to, with what weights and offsets.

A layout is stored as JSON, human-editable (see ``docs/body.md`` for the format)::

    {
      "format": "perfcap-layout/1",
      "units": "cm",
      "skeleton": ["joint_Root", "Hips", ...],      # joint names the layout was made for
      "markers": [
        {"name": "LFHD", "description": "left front head",
         "skin": [{"joint": "Head", "weight": 1.0, "offset": [x, y, z]}]},
        ...
      ]
    }

``offset`` is the marker's position in that joint's local frame (cm); weights of a marker sum to 1.
In memory a layout is dense arrays padded to ``K`` influences (weight 0 on padding), so LBS is one
batched expression.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perfcap.anim.io import write_text_atomic
from perfcap.errors import PerfcapError, no_such

FORMAT = "perfcap-layout/1"
DEFAULT_LAYOUT = Path(__file__).resolve().parent.parent / "data" / "layouts" / "cmu41_bandai.json"


@dataclass
class Layout:
    names: list[str]  # [markers]
    joint_names: list[str]  # skeleton joints the indices refer to
    joints: np.ndarray  # [markers, K] int joint index per influence
    weights: np.ndarray  # [markers, K] skin weight, rows sum to 1, 0 on padding
    offsets: np.ndarray  # [markers, K, 3] offset in the joint's local frame, cm
    descriptions: list[str] | None = None

    @property
    def num_markers(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise PerfcapError(f"unknown marker {name!r}; the layout has: {', '.join(self.names)}") from None

    def indices(self, names: list[str]) -> np.ndarray:
        return np.array([self.index(n) for n in names], dtype=np.int64)

    def primary_joint(self) -> np.ndarray:
        """``[markers]`` the joint with the largest weight for each marker (its rigid segment)."""
        return self.joints[np.arange(self.num_markers), np.argmax(self.weights, axis=1)]

    def for_skeleton(self, joint_names: list[str]) -> "Layout":
        """The same layout with joint indices remapped to another skeleton's joint order (names must exist)."""
        missing = sorted({self.joint_names[j] for j in np.unique(self.joints)} - set(joint_names))
        if missing:
            raise PerfcapError(f"layout uses joints the skeleton lacks: {', '.join(missing)}")
        remap = np.array([joint_names.index(n) if n in joint_names else -1 for n in self.joint_names])
        return Layout(self.names, list(joint_names), remap[self.joints], self.weights.copy(),
                      self.offsets.copy(), self.descriptions)

    def matched_to(self, model: "Layout", source: str = "layout") -> "Layout":
        """This layout in ``model``'s marker order, matched by name (case-insensitive), both on the
        model's skeleton: a network reads markers by position, so a layout listing the model's markers in
        another order is reordered, never taken as is. Markers the model lacks or lacks here, or a marker
        skinned to other joints than the model's, are refused: the network was trained on those."""
        mine = {n.upper(): i for i, n in enumerate(self.names)}
        theirs = [n.upper() for n in model.names]
        lost, extra = [n for n in model.names if n.upper() not in mine], [n for n in self.names if n.upper() not in set(theirs)]
        if lost or extra:
            raise PerfcapError(f"{source}: its markers are not the model's ({len(model.names)} markers); "
                               + (f"missing {', '.join(lost)}" if lost else "")
                               + ("; " if lost and extra else "") + (f"unknown to the model {', '.join(extra)}" if extra else ""))
        mine_sk = self.for_skeleton(model.joint_names)
        offsets = np.zeros_like(model.offsets)
        for m, name in enumerate(model.names):
            i = mine[name.upper()]
            a = {int(j): k for k, (j, w) in enumerate(zip(model.joints[m], model.weights[m])) if w > 0}
            b = {int(j): k for k, (j, w) in enumerate(zip(mine_sk.joints[i], mine_sk.weights[i])) if w > 0}
            if set(a) != set(b):
                raise PerfcapError(f"{source}: marker {name} is skinned to "
                                   f"{', '.join(sorted(model.joint_names[j] for j in b))}, the model's to "
                                   f"{', '.join(sorted(model.joint_names[j] for j in a))}")
            for j, k in a.items():
                offsets[m, k] = mine_sk.offsets[i, b[j]]
        # The model's joints and weights (what the network was trained on), this layout's offsets.
        return Layout(list(model.names), list(model.joint_names), model.joints.copy(), model.weights.copy(),
                      offsets, model.descriptions)

    def to_json(self) -> str:
        markers = []
        for m, name in enumerate(self.names):
            skin = [
                {"joint": self.joint_names[int(self.joints[m, k])], "weight": round(float(self.weights[m, k]), 6),
                 "offset": [round(float(v), 4) for v in self.offsets[m, k]]}
                for k in range(self.joints.shape[1]) if self.weights[m, k] > 0
            ]
            entry = {"name": name}
            if self.descriptions and self.descriptions[m]:
                entry["description"] = self.descriptions[m]
            entry["skin"] = skin
            markers.append(entry)
        doc = {"format": FORMAT, "units": "cm", "skeleton": self.joint_names, "markers": markers}
        # One marker per line block keeps the file diff-able and easy to edit by hand.
        return json.dumps(doc, indent=1) + "\n"


def layout_from_dict(doc: dict, source: str = "<layout>") -> Layout:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PerfcapError(f"{source}: not a perfcap layout (expected \"format\": \"{FORMAT}\")")
    joint_names = doc.get("skeleton")
    markers = doc.get("markers")
    if not isinstance(joint_names, list) or not isinstance(markers, list) or not markers:
        raise PerfcapError(f"{source}: needs a 'skeleton' list of joint names and a non-empty 'markers' list")
    if not all(isinstance(j, str) for j in joint_names) or len(set(joint_names)) != len(joint_names):
        raise PerfcapError(f"{source}: 'skeleton' must list distinct joint names")
    for i, m in enumerate(markers):
        if not isinstance(m, dict) or not isinstance(m.get("skin"), list) or not m["skin"] \
                or not all(isinstance(s, dict) for s in m["skin"]):
            raise PerfcapError(f"{source}: marker {i}: needs a 'name' and a non-empty 'skin' list of "
                               "{\"joint\", \"weight\", \"offset\"} entries")
    k_max = max(len(m["skin"]) for m in markers)
    n = len(markers)
    joints = np.zeros((n, k_max), dtype=np.int64)
    weights = np.zeros((n, k_max))
    offsets = np.zeros((n, k_max, 3))
    names, descs = [], []
    for i, m in enumerate(markers):
        name = m.get("name")
        where = f"{source}: marker {i} ({str(name)[:40] if name is not None else '?'})"
        if not isinstance(name, str) or not name:
            raise PerfcapError(f"{where}: missing 'name'")
        if name in names:
            raise PerfcapError(f"{where}: duplicate marker name")
        for k, s in enumerate(m["skin"]):
            jn = s.get("joint")
            if not isinstance(jn, str) or jn not in joint_names:
                raise PerfcapError(f"{where}: unknown joint {str(jn)[:40]!r} (skeleton joints: "
                                   f"{', '.join(joint_names)[:300]})")
            w, off = s.get("weight", 1.0), s.get("offset")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not isinstance(off, list) or len(off) != 3 \
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in off):
                raise PerfcapError(f"{where}: weight must be a number and offset three numbers")
            off = np.asarray([float(v) if abs(v) < 1e300 else np.inf for v in off])  # a JSON int may be huge
            w = float(w) if abs(w) < 1e300 else np.inf
            if not np.all(np.isfinite(off)) or not np.isfinite(w) or w <= 0:
                raise PerfcapError(f"{where}: weight must be > 0 and offset three finite numbers")
            joints[i, k], weights[i, k], offsets[i, k] = joint_names.index(jn), w, off
        total = weights[i].sum()
        if abs(total - 1.0) > 1e-3:
            raise PerfcapError(f"{where}: skin weights sum to {total:.4f}, must sum to 1")
        weights[i] /= total
        names.append(name)
        descs.append(str(m.get("description", "")))
    return Layout(names, list(joint_names), joints, weights, offsets, descs)


def read_layout(path: str | os.PathLike | None = None) -> Layout:
    """Read a layout JSON file; ``None`` reads the default 41-marker CMU/HDM05 set on the Bandai skeleton."""
    from perfcap.anim.io import read_text

    p = Path(path) if path is not None else DEFAULT_LAYOUT
    if not p.exists():
        raise no_such(p, hint="a layout file")
    try:
        doc = json.loads(read_text(p, "a layout file (JSON)"))
    except json.JSONDecodeError as e:
        raise PerfcapError(f"{p}: line {e.lineno}: not valid JSON ({e.msg})") from None
    except RecursionError:
        raise PerfcapError(f"{p}: not valid JSON (nested too deeply)") from None
    return layout_from_dict(doc, str(p))


def write_layout(path: str | os.PathLike, layout: Layout) -> Path:
    return write_text_atomic(path, layout.to_json())
