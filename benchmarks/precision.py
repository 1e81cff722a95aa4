"""bf16 against fp32 for every stage's network, at the input shape and through the call the stage runs
(issue 12, item 5: the precision chosen by what the CPU runs fast).

Per stage: milliseconds per call (best of ``--repeat`` after warm-up) in fp32 and in bf16 autocast. The inputs
have the real shapes and random values: this times the arithmetic only. Accuracy is each stage's own
evaluation on real data, run with ``PERFCAP_PRECISION=fp32`` and ``=bf16`` (figures in docs/precision.md).

    .venv/bin/python benchmarks/precision.py [--threads 1 2] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from perfcap.config import cpu_has_fast_bf16, cpu_name


def best_ms(fn, repeat: int) -> float:
    fn()
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * min(times)


def body(bf16: bool):
    from perfcap.body.solve import load_solver, run_network

    solver = load_solver()
    lay = solver.layout
    x = torch.randn(4096, lay.num_markers, 3) * 30  # local markers, cm: one network_batch of frames
    vis = torch.ones(4096, lay.num_markers, dtype=torch.bool)
    cfg = torch.as_tensor(lay.weights[..., None] * lay.offsets, dtype=torch.float32)
    return lambda: run_network(solver, x, vis, cfg, chunk=4096, bf16=bf16)


def face_net(path, loader, batch: int, bf16: bool, wrap=None):
    from perfcap.modelfile import inference_net

    model, pkg = loader(path)
    size = model.cfg.size
    net = wrap(model, pkg) if wrap else model
    x = torch.rand(batch, 1, size, size) * 2 - 1
    traced = inference_net(net, x, bf16)

    def call():
        with torch.inference_mode():
            return traced(x)
    return call


def tracker(bf16: bool):
    from perfcap.cli.face import DEFAULT_MODEL
    from perfcap.face.train import load_model

    return face_net(DEFAULT_MODEL, load_model, 1, bf16)


def rig(bf16: bool):
    from perfcap.face.rig import DEFAULT_RIG, MirrorAverage
    from perfcap.face.rig_train import load_rig

    def mirrored(model, pkg):
        return MirrorAverage(model, [str(n) for n in pkg["meta"]["names"]])
    return face_net(DEFAULT_RIG, load_rig, 1, bf16, mirrored)


def part(key: str):
    """The part network ``key`` of the shipped rig at the batch ``rig_video`` reads it (32 frames' crops)."""
    def make(bf16: bool):
        from perfcap.face.parts import PARTS, part_of
        from perfcap.face.rig import DEFAULT_RIG, PART_BATCH

        p = PARTS[key]
        return face_net(DEFAULT_RIG, lambda f: (part_of(p, f), {}), p.views * PART_BATCH, bf16)
    return make


def speech(bf16: bool):
    from perfcap.speech.infer import _window, load_model

    model = load_model()
    x = np.random.default_rng(0).standard_normal((6000 + 2 * 256, model.cfg.n_in)).astype(np.float32)
    def call():
        with torch.inference_mode():
            return _window(model, x, 0, len(x), 0, bf16)
    return call


STAGES = {"body solve network (4,096 frames)": body, "face tracker (1 crop)": tracker,
          "face rig, mirrored (1 crop, 2 reads)": rig, "eyes (32 frames, 64 crops)": part("eyes"),
          "mouth (32 frames, 64 crops: each with its mirror)": part("mouth"),
          "speech U-Net (60 s window)": speech}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--stages", nargs="*", default=list(STAGES))
    a = ap.parse_args()
    print(f"CPU: {cpu_name()}; stages that follow the CPU run {'bf16' if cpu_has_fast_bf16() else 'fp32'} here")
    for th in a.threads:
        torch.set_num_threads(th)
        for name in a.stages:
            torch.manual_seed(0)
            t32, t16 = best_ms(STAGES[name](False), a.repeat), best_ms(STAGES[name](True), a.repeat)
            print(f"threads {th}, {name}: fp32 {t32:.2f} ms, bf16 {t16:.2f} ms (bf16 {t32 / t16:.2f}x as fast)",
                  flush=True)


if __name__ == "__main__":
    main()
