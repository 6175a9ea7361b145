"""Render stage-one templates (their canonical-pose meshes) from the front and the side.

    .venv/bin/python tools/figure_template.py \
        --template runs/eval_gown/runs/gown/fite/template.npz --out docs/images/gown_template.png

Several templates (``--template A,B --labels a,b``) give one row each, every row at the same
scale and centre (the first template's), so their shapes compare directly.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from figure_avatar import draw_panel, save_figure


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fite_core.template.package import ClothedTemplate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    ap.add_argument("--template", required=True,
                    help="template .npz file(s), comma-separated: one row each")
    ap.add_argument("--labels", default="", help="row labels, comma-separated")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args()
    paths = [Path(p) for p in args.template.split(",") if p]
    labels = [t for t in args.labels.split(",") if t] or [p.stem for p in paths]
    templates = [ClothedTemplate.load(p) for p in paths]
    centre = templates[0].mesh_vertices.mean(0)
    fig = plt.figure(figsize=(6.4, 3.4 * len(templates)))
    for r, (tpl, label) in enumerate(zip(templates, labels, strict=True)):
        mesh = (tpl.mesh_vertices, tpl.mesh_faces)
        for c, (view, azim) in enumerate((("front", -90.0), ("side", 0.0))):
            draw_panel(fig, len(templates), 2, 2 * r + c + 1,
                       f"{label}, {view}" if c == 0 else
                       f"{view}, {len(tpl.mesh_vertices)} vertices", centre,
                       mesh=mesh, azim=azim)
    save_figure(fig, args.out)


if __name__ == "__main__":
    main()
