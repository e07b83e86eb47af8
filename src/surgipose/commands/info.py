"""``surgipose tool-info``: load a tool model and print its structure and FK at q = 0."""
from __future__ import annotations


def register(sub):
    p = sub.add_parser("tool-info", help="load a tool (built-in or URDF) and print links, parts, FK checks")
    p.add_argument("--tool", default="builtin", help="URDF path, or 'builtin' (default)")
    p.set_defaults(func=run)


def run(args):
    import numpy as np

    from ..tool import load_tool

    m = load_tool(args.tool)
    T = m.fk_numpy(np.zeros(3))
    print(f"{m.name}  ({m.source})")
    print(f"  shaft radius {m.shaft_radius * 1e3:.2f} mm, limits (deg) {m.spec.limits.as_degrees()}")
    for ln in m.links:
        faces = sum(len(v.mesh.faces) for v in m.links[ln].visuals)
        print(f"  link {ln:<20} part {m.link_parts[ln]:<6} faces {faces:>7}  origin(q=0) {np.round(T[ln][:3, 3] * 1e3, 3)} mm")
    print(f"  tool tip at q=0: {np.round(T['tooltip'][:3, 3] * 1e3, 3)} mm")
    return 0
