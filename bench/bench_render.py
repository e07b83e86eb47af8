"""Renderer speed: ms per forward+backward (and forward only) per backend and crop size, and
batched forward-only scoring of 324 hypotheses at 64^2.  Run: .venv/bin/python bench/bench_render.py"""
import argparse
import time

import numpy as np
import torch

from surgipose.render.fit import get_primitives, random_views
from surgipose.render.mesh import MeshRenderer
from surgipose.render.base import RenderSettings
from surgipose.render.primitives import PrimitiveRenderer
from surgipose.tool import load_tool


def timeit(fn, n):
    fn()
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tool", default="builtin")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=30)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = load_tool(a.tool)
    prims = get_primitives(model)
    print(f"tool {model.name}: {len(prims)} round cones; torch threads {a.threads}; device cpu")
    print(f"{'backend':<8} {'crop':>5} {'fwd+bwd ms':>11} {'fwd ms':>8}")
    for backend in ["numba", "torch"]:
        r = PrimitiveRenderer(model, prims, backend)
        for S in (96, 128, 192):
            T, q, K = random_views(model, 1, S, seed=0)[0]
            T = torch.tensor(T, dtype=torch.float32)[None]
            K = torch.tensor(K, dtype=torch.float32)[None]
            qq = torch.tensor(q, dtype=torch.float32)[None].requires_grad_()
            Tp = T.clone().requires_grad_()
            tgt = torch.rand(1, S, S)

            def fb():
                o = r.render(Tp, qq, K, (S, S))
                ((o.alpha - tgt) ** 2).mean().add((o.rgb ** 2).mean()).backward()

            def fo():
                with torch.no_grad():
                    r.render(Tp, qq, K, (S, S))

            print(f"{backend:<8} {S:>4}² {timeit(fb, a.reps):>11.2f} {timeit(fo, a.reps):>8.2f}")
    v = random_views(model, 324, 64, seed=1)
    T = torch.tensor(np.stack([x[0] for x in v]), dtype=torch.float32)
    q = torch.tensor(np.stack([x[1] for x in v]), dtype=torch.float32)
    K = torch.tensor(np.stack([x[2] for x in v]), dtype=torch.float32)
    modes = {"silhouette only": RenderSettings(want_rgb=False, want_parts=False, want_depth=False),
             "silhouette+rgb (coarse scoring)": RenderSettings(want_parts=False, want_depth=False),
             "all outputs": RenderSettings()}
    for backend in ["numba", "torch"]:
        r = PrimitiveRenderer(model, prims, backend)
        for name, st in modes.items():
            if backend == "torch" and name != "all outputs":
                continue            # the torch backend computes every output anyway

            def batch():
                with torch.no_grad():
                    r.render(T, q, K, (64, 64), st)

            print(f"{backend:<8} 324 hypotheses at 64², forward only, {name}: "
                  f"{timeit(batch, max(3, a.reps // 5)):.1f} ms")
    # the exact-mesh backend: one Gauss-Newton pass (render + normal equations, what an LM iteration
    # costs), autograd forward+backward of the silhouette, and forward only
    mesh = MeshRenderer(model)
    print(f"mesh: {len(mesh.meshes.faces)} triangles, supersampling {mesh.S}x{mesh.S}")
    print(f"{'backend':<8} {'crop':>5} {'GN pass ms':>11} {'fwd+bwd ms':>11} {'fwd ms':>8}")
    sil = RenderSettings(want_rgb=False, want_parts=False, want_depth=False)
    for S in (64, 96, 128, 192):
        T, q, K = random_views(model, 1, S, seed=0)[0]
        tgt = (np.random.default_rng(0).random((S, S)) > 0.5).astype(float)
        valid = np.ones((S, S))
        Tt = torch.tensor(T)[None].requires_grad_()
        qt = torch.tensor(q)[None].requires_grad_()
        Kt = torch.tensor(K)

        def fb():
            o = mesh.render(Tt, qt, Kt, (S, S), sil)
            ((o.alpha - torch.tensor(tgt)) ** 2).mean().backward()

        def fo():
            with torch.no_grad():
                mesh.render(Tt, qt, Kt, (S, S), sil)

        def gn_pass():       # a new state each time, as in an LM iteration (not the last two states' cached draws)
            mesh._drawn.clear()
            mesh._memo = None
            mesh.gauss_newton(T, q, K, tgt, None, valid, 0.01, 0.0, True)

        gn = timeit(gn_pass, a.reps)
        print(f"{'mesh':<8} {S:>4}² {gn:>11.2f} {timeit(fb, a.reps):>11.2f} {timeit(fo, a.reps):>8.2f}")

if __name__ == "__main__":
    main()
