"""Model files (``torch.save`` checkpoints) read safely: plain data only, a checked config, and the network
built only once the file's weights are known to fit it.

A damaged or foreign file must not run code (``weights_only``), crash, or make the loader allocate what a
config says: a config with ``width`` 2**31 would build a network of petabytes before ``load_state_dict``
could notice the file holds a few MB. So the network is first built on the ``meta`` device (shapes, no
memory), its keys and shapes compared with the file's tensors, and only then built for real.
"""

from __future__ import annotations

import math
import os
import pickle
from dataclasses import fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from perfcap.errors import PerfcapError

MAX_SIZE = 8192  # any size in a model config (widths, blocks, markers, points): beyond is damage


def load_checkpoint(path: str | os.PathLike, what: str) -> dict:
    """A model file's contents, read with ``weights_only=True``; every way a damaged one fails is one
    clear error naming ``what`` it should have been."""
    p = Path(path)
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise PerfcapError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise PerfcapError(f"{p}: is a folder, not {what}") from None
    except pickle.UnpicklingError as e:
        # the first line only: torch's message goes on with how to load the file anyway
        raise PerfcapError(f"{p}: not {what}, refused: it holds objects other than tensors and plain data, which "
                           f"loading would run as code ({str(e).splitlines()[0][:200] if str(e) else ''})") from None
    except Exception as e:  # noqa: BLE001 - torch.load fails on a damaged file in many ways (zip, pickle, storage)
        raise PerfcapError(f"{p}: not {what} ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ck, dict):
        raise PerfcapError(f"{p}: not {what} (holds a {type(ck).__name__}, not a dict)")
    return ck


def config_from(cls, doc, p: Path, what: str):
    """The dataclass ``cls`` from a model file's config dict: known keys only, each of its field's type
    (a list stands for a tuple), sizes 0 .. :data:`MAX_SIZE`, floats finite."""
    if not isinstance(doc, dict):
        raise PerfcapError(f"{p}: not {what} (no model config)")
    default = cls()
    known = {f.name for f in fields(cls)}
    unknown = sorted(str(k) for k in doc if k not in known)
    if unknown:
        raise PerfcapError(f"{p}: not {what} (unknown config keys {', '.join(unknown)[:200]})")
    out = {}
    for k, v in doc.items():
        want = getattr(default, k)
        if isinstance(want, tuple):
            ok = isinstance(v, (list, tuple)) and 0 < len(v) <= 64 and all(_size_ok(x) for x in v)
            v = tuple(v) if ok else v
        elif isinstance(want, bool):
            ok = isinstance(v, bool)
        elif isinstance(want, int):
            ok = _size_ok(v)
        elif isinstance(want, float):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        else:
            ok = isinstance(v, type(want))
        if not ok:
            raise PerfcapError(f"{p}: not {what} (config {k} = {str(v)[:60]})")
        out[k] = v
    return cls(**out)


def _size_ok(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_SIZE


def build_model(factory: Callable[[], torch.nn.Module], state: dict, p: Path, what: str) -> torch.nn.Module:
    """``factory()`` loaded with copies of the file's weights ``state`` in the network's own dtypes (float32
    weights from a float16 file), in eval mode.

    The network is built on the meta device first: a file whose tensors are not exactly its keys and
    shapes, or hold NaN or infinity, is refused before any real memory is allocated for it.
    """
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PerfcapError(f"{p}: not {what} (its weights are not a table of tensors)")
    try:
        with torch.device("meta"):
            probe = factory()
    except (TypeError, ValueError, RuntimeError, ZeroDivisionError) as e:  # sizes torch refuses
        raise PerfcapError(f"{p}: not {what} (config builds no network: {str(e)[:200]})") from None
    slots = probe.state_dict()
    want, dtypes = {k: tuple(v.shape) for k, v in slots.items()}, {k: v.dtype for k, v in slots.items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if want != got:
        diff = sorted(set(want) ^ set(got)) or [k for k in want if want[k] != got[k]]
        k = diff[0]
        raise PerfcapError(f"{p}: not {what} (weights do not fit its config: {str(k)[:80]} is "
                           f"{got.get(k, 'missing')} in the file, the network needs {want.get(k, 'none')})")
    for k, v in state.items():
        if v.is_floating_point() and not torch.isfinite(v).all():
            raise PerfcapError(f"{p}: not {what} (weight {k} holds NaN or infinity: a damaged file)")
    # The probe's shapes are checked and the file fills every parameter and buffer (strict load), so the
    # probe takes the file's tensors as its own (``assign``): a random init of millions of weights is
    # start-up time, and ``to_empty`` imports torch's reference ops (0.4 s). Copies in the network's own
    # dtypes (float32 weights from a float16 file), so that training the network leaves the loaded file's
    # tensors as they were.
    probe.load_state_dict({k: v.to(dtypes[k], copy=True) for k, v in state.items()}, assign=True)
    left = [k for k, v in [*probe.named_parameters(), *probe.named_buffers()] if v.is_meta]
    if left:
        raise PerfcapError(f"{p}: not {what} (the file does not hold {left[0]})")
    return probe.eval()


def plain(x):
    """``x`` with every numpy array (and number) made a torch tensor (a Python number): what
    ``torch.load(weights_only=True)`` reads without unpickling any other object."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x


def inference_net(model: torch.nn.Module, example: torch.Tensor, bf16: bool = False,
                  warmup: int = 3) -> torch.nn.Module:
    """``model`` traced on ``example``, frozen (batch norm folded into the convolutions) and fused by oneDNN
    Graph (a convolution, its bias and ReLU one kernel), in bf16 when ``bf16`` (autocast traced into the
    graph). The face rig network at batch 1 ran in 1.45 ms against 2.8 frozen alone, outputs equal to 2e-6
    (Xeon with AMX, one thread). The fusion is compiled on the first runs at ``example``'s shape, which run
    here; other shapes run unfused. Where tracing or fusion fails, the plain network is returned."""
    was = torch.jit.onednn_fusion_enabled()
    torch.jit.enable_onednn_fusion(True)
    try:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            net = torch.jit.freeze(torch.jit.trace(model.eval(), example, check_trace=False))
            for _ in range(warmup):
                net(example)
        return net
    except RuntimeError:  # a torch build or CPU without oneDNN Graph: eager is slower, never wrong
        return model.eval()
    finally:
        torch.jit.enable_onednn_fusion(was)

