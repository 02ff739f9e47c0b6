"""The pose graph as a g2o file that says how Cairn solved it: stamps, edge kinds and robust kernels.

The body is graph.exports.write_g2o's (``VERTEX_SE2`` per keyframe, map frame; ``EDGE_SE2``
with the information matrix in x, y, θ; ``FIX 0``). Comment lines, which g2o and
graph.exports.read_g2o skip, add what the format has no field for:

    # CAIRN_KERNEL Cauchy <c>           the robust edges' kernel, on the whitened residual
    # CAIRN_STAMP <vertex> <stamp s>    each keyframe's stamp
    # CAIRN_EDGE <i> <j> <kind> <0|1>   each edge's kind (odometry, scan, fused, loop, refinement)
                                        and whether it carried the kernel

Re-solving with a Cauchy kernel of width c on the edges marked 1 (and Gaussian errors on
the rest) reproduces Cairn's pose graph; line-landmark and camera-spot factors are not in
the file, so with those in a session the result differs by what they added.
"""
from __future__ import annotations

import io

from cairn.graph.exports import write_g2o
from cairn.graph.snapshot import Snapshot


def annotated_g2o(snapshot: Snapshot, cauchy_scale: float, line_factors: int = 0, spot_factors: int = 0) -> str:
    """The snapshot's keyframe graph as g2o text, with the ``CAIRN_*`` comment lines above."""
    out = io.StringIO()
    out.write("# Cairn pose graph: VERTEX_SE2 = keyframe base poses, map frame (m, rad); EDGE_SE2 = pose of j in i "
              "with its information (x, y, theta)\n")
    out.write(f"# CAIRN_KERNEL Cauchy {cauchy_scale:.9g}\n")
    if line_factors or spot_factors:
        out.write(f"# not in this file: {line_factors} line-landmark and {spot_factors} camera-spot factors of the "
                  "estimate\n")
    stamps = snapshot.stamps[snapshot.keyframe_index]
    for i, t in enumerate(stamps):
        out.write(f"# CAIRN_STAMP {i} {float(t):.9f}\n")
    for e in snapshot.edges:
        out.write(f"# CAIRN_EDGE {e.i} {e.j} {e.kind} {int(bool(getattr(e, 'robust', False)))}\n")
    write_g2o(out, snapshot.keyframe_poses, snapshot.edges)
    return out.getvalue()
