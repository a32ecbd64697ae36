"""One large EFGM cantilever solve, everything included, with cost per DOF and peak memory.

``python -m studies.performance.large_solve SPACING`` (e.g. 0.0243 for ~1e6 nodes; needs ~12 GB).
Prints one line; run each size in its own process so the peak RSS belongs to that size.
"""

import sys
import time

import meshfree
from meshfree.results import peak_rss_mb
from studies.output import REPO


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    h = float(argv[0])
    scene = meshfree.Scene.from_toml(REPO / "examples" / "cantilever.toml").with_overrides(spacing=h)
    start = time.perf_counter()
    r = meshfree.solve(scene)
    total = time.perf_counter() - start
    st = r.stats
    print(f"h={h:g} nodes={st['n_nodes']} dofs={st['dofs']} nnz={st['nnz']} total={total:.1f}s "
          f"us/dof={1e6 * total / st['dofs']:.1f} phases={ {k: round(v, 1) for k, v in st['timings'].items()} } "
          f"peak={peak_rss_mb():.0f}MB tip_uy={r.displacement([[48.0, 0.0]])[0, 1]:.6e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
