"""MLS shape functions: partition of unity, polynomial reproduction, gradients, invariance to
coordinate offset and scale, and the named error for a singular moment matrix."""

import numpy as np
import pytest

import meshfree
from meshfree.efgm.mls import shape_functions
from meshfree.efgm import workers


def scattered(dim, n, seed=0):
    rng = np.random.default_rng(seed)
    nodes = rng.random((n, dim))
    points = 0.15 + 0.7 * rng.random((300, dim))
    return nodes, points, n ** (-1.0 / dim)


def poly(points, basis):
    """A linear or quadratic test field and its gradient (n, dim)."""
    x = points
    dim = x.shape[1]
    a = np.arange(1, dim + 1, dtype=float)
    f = 0.5 + x @ a
    g = np.tile(a, (len(x), 1))
    if basis == "quadratic":
        f = f + 0.7 * x[:, 0] ** 2 - 1.3 * x[:, 0] * x[:, 1] + 0.4 * x[:, -1] ** 2
        g = g.copy()
        g[:, 0] += 1.4 * x[:, 0] - 1.3 * x[:, 1]
        g[:, 1] += -1.3 * x[:, 0]
        g[:, -1] += 0.8 * x[:, -1]
    return f, g


CASES = [(dim, basis, support) for dim in (2, 3) for basis in ("linear", "quadratic")
         for support in ("circle", "rectangle")]


@pytest.mark.parametrize("dim,basis,support", CASES)
@pytest.mark.parametrize("offset,scale", [(0.0, 1.0), (1e5, 1.0), (0.0, 1e-3)])
def test_reproduction(dim, basis, support, offset, scale):
    nodes, points, h = scattered(dim, 300 if dim == 2 else 700)
    dil = 2.2 if basis == "linear" else 3.0
    N, X = nodes * scale + offset, points * scale + offset
    Phi, grads = shape_functions(N, X, dil * h * scale, basis, support=support)
    assert Phi.shape == (len(X), len(N))
    assert np.abs(np.asarray(Phi.sum(axis=1)).ravel() - 1).max() < 1e-10
    # fields defined in the unscaled frame so the tolerance is relative to O(1) values; (N - offset) is
    # exact in floating point, so the test measures the method, not the rounding of the inputs
    f_nodes, _ = poly((N - offset) / scale, basis)
    f_pts, g_pts = poly((X - offset) / scale, basis)
    assert np.abs(Phi @ f_nodes - f_pts).max() < 1e-10
    for k in range(dim):
        assert np.abs((grads[k] @ f_nodes) * scale - g_pts[:, k]).max() < 1e-10
    # derivatives of the partition of unity vanish
    for k in range(dim):
        assert np.abs(np.asarray(grads[k].sum(axis=1)).ravel()).max() * scale < 1e-10


@pytest.mark.parametrize("dim,support", [(2, "circle"), (2, "rectangle"), (3, "circle")])
def test_gradients_match_finite_differences(dim, support):
    nodes, points, h = scattered(dim, 200 if dim == 2 else 500, seed=3)
    r = 2.5 * h
    _, grads = shape_functions(nodes, points, r, support=support)
    step = 1e-6
    for k in range(dim):
        e = np.zeros(dim)
        e[k] = step
        fd = (shape_functions(nodes, points + e, r, support=support, derivatives=False)[0]
              - shape_functions(nodes, points - e, r, support=support, derivatives=False)[0]) / (2 * step)
        # central differences of a C1 (cubic spline) function: error O(step^2 * |phi'''|) ~ 1e-6 relative
        scale = abs(grads[k]).max()
        assert abs(fd - grads[k]).max() < 1e-5 * scale


def test_per_node_radius_and_rectangle_widths():
    nodes, points, h = scattered(2, 250, seed=5)
    rng = np.random.default_rng(1)
    radius = (2.0 + rng.random(len(nodes))) * h
    Phi, _ = shape_functions(nodes, points, radius)
    f, _ = poly(nodes, "linear")
    assert np.abs(Phi @ f - poly(points, "linear")[0]).max() < 1e-10
    widths = np.column_stack([radius, 1.3 * radius])
    Phi, _ = shape_functions(nodes, points, widths, support="rectangle")
    assert np.abs(Phi @ f - poly(points, "linear")[0]).max() < 1e-10


def test_singular_moment_matrix_names_point_and_neighbours():
    nodes, points, h = scattered(2, 100)
    with pytest.raises(meshfree.SingularMomentError) as err:
        shape_functions(nodes, points, 0.6 * h)
    msg = str(err.value)
    assert "point" in msg and "neighbours" in msg
    assert err.value.n_neighbours is not None and err.value.n_neighbours >= 0
    assert err.value.point is not None and err.value.point.shape == (2,)


def test_collinear_neighbours_are_detected():
    # nodes on a line cannot support a 2D linear basis: the moment matrix is singular everywhere
    nodes = np.column_stack([np.linspace(0, 1, 20), np.zeros(20)])
    with pytest.raises(meshfree.SingularMomentError):
        shape_functions(nodes, np.array([[0.5, 0.0]]), 0.3)


@pytest.mark.parametrize("dilation", [2.0, 0.7])
def test_adaptive_shape_functions_equal_radii_then_evaluation(dilation):
    """The fused first check returns the same supports as adaptive_radii and, when no support had to
    grow, exactly the shape functions evaluated afterwards with them; after growth it returns none."""
    from meshfree.efgm.mls import adaptive_radii, adaptive_shape_functions
    nodes, points, h = scattered(2, 400, seed=3)
    extra = np.random.default_rng(4).random((50, 2))                # sample points checked, not evaluated
    sample = np.concatenate([points, extra])
    r0 = np.full(len(nodes), dilation * h)
    radius, Phi, grads = adaptive_shape_functions(nodes, sample, r0, len(points))
    assert np.array_equal(radius, adaptive_radii(nodes, sample, r0))
    if dilation < 1:                                                 # too small: supports grew
        assert Phi is None and grads is None and radius.max() > r0.max()
        return
    ref, ref_grads = shape_functions(nodes, points, radius)
    assert (Phi != ref).nnz == 0 and all((a != b).nnz == 0 for a, b in zip(grads, ref_grads))
    with pytest.raises(meshfree.SingularMomentError):
        adaptive_shape_functions(nodes, sample, np.full(len(nodes), 0.7 * h), len(points), adaptive=False)


def test_blockwise_csr_equals_one_block_whatever_the_capacity_estimate(monkeypatch):
    """The CSR arrays are filled block by block into buffers sized from the first blocks' entries per
    row. Points sorted from the sparse corner (few neighbours) to the dense centre make that estimate
    too small, so the buffers must grow; the pattern is the same as with large blocks, bit for bit, and
    the values to rounding (other blocks pad the moment sums to other widths)."""
    from meshfree.efgm import mls
    rng = np.random.default_rng(7)
    nodes = np.concatenate([rng.random((600, 2)), 0.4 + 0.2 * rng.random((600, 2))])   # dense centre
    points = rng.random((3000, 2))
    points = points[np.argsort(np.abs(points - 0.5).max(axis=1))[::-1]]                 # corner first
    ref = shape_functions(nodes, points, 0.12)
    monkeypatch.setattr(mls, "FIRST_BLOCK", 16)
    monkeypatch.setattr(mls, "BLOCK_ENTRIES", 2000)              # later blocks of 256 points
    grown = []
    append = mls.Appender.append

    def spy(self, parts, rows_done):
        before = len(self.arrays[0])
        append(self, parts, rows_done)
        grown.append(len(self.arrays[0]) > before > 0)
    monkeypatch.setattr(mls.Appender, "append", spy)
    Phi, grads = shape_functions(nodes, points, 0.12)
    assert sum(grown) >= 1                                        # the estimate was short at least once
    for a, b in zip([Phi] + grads, [ref[0]] + ref[1]):
        assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
        assert np.allclose(a.data, b.data, rtol=0, atol=1e-12 * abs(b.data).max())
    assert Phi.nnz == ref[0].nnz and len(Phi.data) == Phi.nnz


def test_gradients_without_values_equal_the_full_evaluation():
    """values=False (static stiffness: only gradients) gives the same gradients bit for bit, and no
    values; the adaptive first check does the same."""
    from meshfree.efgm.mls import adaptive_shape_functions
    nodes, points, h = scattered(2, 400, seed=5)
    Phi, grads = shape_functions(nodes, points, 2.0 * h)
    none, only = shape_functions(nodes, points, 2.0 * h, values=False)
    assert none is None and len(only) == 2
    assert all((a != b).nnz == 0 and np.array_equal(a.indices, b.indices) for a, b in zip(only, grads))
    radius, none, only = adaptive_shape_functions(nodes, points, np.full(len(nodes), 2.0 * h), len(points),
                                                  values=False)
    ref = shape_functions(nodes, points, radius)[1]
    assert none is None and all((a != b).nnz == 0 for a, b in zip(only, ref))
    with pytest.raises(ValueError, match="values=False"):
        shape_functions(nodes, points, 2.0 * h, values=False, derivatives=False)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("support", ["circle", "rectangle"])
def test_neighbour_lists_equal_a_brute_force_search(dim, support):
    """find_neighbours (cell grid, ball-chord cut, one flat sort) against every node-point distance:
    same nodes per point, ascending, padding last and 0; with variable radii and visibility bits."""
    from meshfree.efgm.mls import find_neighbours
    rng = np.random.default_rng(3 + dim)
    n = 1500 if dim == 2 else 3000
    nodes = rng.random((n, dim))
    points = rng.uniform(-0.1, 1.1, (2500, dim))         # some outside the nodes' box
    h = n ** (-1.0 / dim)
    radius = 2.0 * h * rng.uniform(0.7, 1.4, (n, dim) if support == "rectangle" else n)
    labels = rng.integers(0, 2, len(points))
    bits = rng.choice([1, 2, 3], n, p=[0.2, 0.2, 0.6])
    for kw in ({}, {"point_labels": labels, "node_bits": bits}):
        nb = find_neighbours(nodes, points, radius, support, **kw)
        diff = points[:, None, :] - nodes[None, :, :]
        rad = radius[None, :] if support == "circle" else radius[None, :, :]
        cover = (np.sqrt((diff ** 2).sum(-1)) < rad) if support == "circle" else np.all(np.abs(diff) < rad, -1)
        if kw:
            cover &= ((bits[None, :] >> labels[:, None]) & 1).astype(bool)
        assert np.array_equal(nb.count, cover.sum(1))
        assert nb.count.min() == 0 and nb.count.max() > 10          # empty rows and full rows both occur
        for i in range(len(points)):
            c = nb.count[i]
            assert np.array_equal(nb.index[i, :c], np.flatnonzero(cover[i]))
            assert nb.mask[i, :c].all() and not nb.mask[i, c:].any() and not nb.index[i, c:].any()


def test_threads_give_the_same_csr_bit_for_bit_and_the_same_failures(monkeypatch):
    """The blocks' evaluation runs in worker threads (mls.threads()); the blocks are cut the same way
    for any number of threads, so every entry, the pattern and the first failing point named are the
    same as in one thread."""
    from meshfree.efgm import mls
    monkeypatch.setattr(mls, "FIRST_BLOCK", 64)
    monkeypatch.setattr(mls, "BLOCK_ENTRIES", 4000)              # later blocks of ~256 points
    nodes, points, h = scattered(2, 900, seed=11)
    points = 0.1 + 0.8 * np.random.default_rng(12).random((5000, 2))
    runs = {}
    for n in (1, 2, 3):
        with workers.using_threads(n):
            assert mls.threads() == n
            runs[n] = shape_functions(nodes, points, 2.5 * h)
    for n in (2, 3):
        for a, b in zip([runs[n][0]] + runs[n][1], [runs[1][0]] + runs[1][1]):
            assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
            assert np.array_equal(a.data, b.data)
    messages = {}
    for n in (1, 3):                       # too small a support: many points fail, in several blocks
        with workers.using_threads(n), pytest.raises(meshfree.SingularMomentError) as err:
            shape_functions(nodes, points, 0.8 * h)
        messages[n] = str(err.value)
    assert messages[1] == messages[3] and "such points" in messages[1]


def test_in_order_yields_in_job_order_draws_jobs_lazily_and_raises_a_jobs_error_at_its_turn():
    import time
    from meshfree.efgm import mls
    drawn = []

    def work(i):
        time.sleep(0.02 * (5 - i))                      # later jobs finish first
        if i == 4:
            raise ValueError("job 4")
        return i * i

    def jobs(n):
        for i in range(n):
            drawn.append(i)
            yield i, work, (i,)

    for n_threads in (1, 2, 3):
        drawn.clear()
        got = []
        with pytest.raises(ValueError, match="job 4"):
            for tag, value in mls.in_order(jobs(6), n_threads):
                got.append((tag, value))
                assert len(drawn) <= tag + 1 + (n_threads if n_threads > 1 else 0)
        assert got == [(i, i * i) for i in range(4)]


def test_thread_setting_is_checked_and_named(monkeypatch):
    from meshfree.efgm import mls
    monkeypatch.setattr(workers, "_threads", None)
    monkeypatch.setenv(workers.THREADS_ENV, "3")
    assert mls.threads() == 3
    monkeypatch.setenv(workers.THREADS_ENV, "two")
    with pytest.raises(meshfree.SceneError, match=r"environment: \[MESHFREE_THREADS\] .*'two'"):
        mls.threads()
    monkeypatch.setenv(workers.THREADS_ENV, "0")
    with pytest.raises(meshfree.SceneError, match="MESHFREE_THREADS"):
        mls.threads()
    monkeypatch.delenv(workers.THREADS_ENV)
    assert 1 <= mls.threads() <= workers.MAX_DEFAULT_THREADS
    for bad in (0, 1.5, -2):
        with pytest.raises(ValueError, match="set_threads"):
            workers.set_threads(bad)
    with workers.using_threads(2):
        assert mls.threads() == 2
    assert workers._threads is None


def test_threads_work_in_a_forked_child_of_a_process_that_used_them():
    """A forked worker (studies/tradeoff's process pool) inherits the thread pool but not its threads;
    it must make its own rather than wait forever on work queued to dead threads."""
    import multiprocessing
    from meshfree.efgm import mls
    nodes, _, h = scattered(2, 900, seed=11)
    points = 0.1 + 0.8 * np.random.default_rng(12).random((6000, 2))
    with workers.using_threads(2):
        ref = shape_functions(nodes, points, 2.5 * h)[0]
        with multiprocessing.get_context("fork").Pool(1) as pool:
            result = pool.apply_async(_child_shape_sum, (nodes, points, 2.5 * h))
            total = result.get(timeout=60)
    assert total == float(ref.sum())


def _child_shape_sum(nodes, points, radius):
    from meshfree.efgm import mls
    with workers.using_threads(2):
        return float(shape_functions(nodes, points, radius)[0].sum())
