"""The compared models and their reduced-order filters: EFGM and P1 on the LV phantom's nodes.

Each model is the phantom (the LV tracking study's shell and nodes, ``phantom.mesh_size``) with the truth's
material (transversely isotropic along the same helix fibres: the models know the fibre architecture, as
the 2D study's anisotropic models do), density and Rayleigh damping of ``[model]``, and the truth's base
condition (held in z by a penalty, in x and y by the truth's spring). It is dynamic,
M V'' + C V' + (K + K^b) V = f, discretised exactly per frame (meshfree.tracking.reduced).

Nothing but the boundary data drives it: the loads of the cycle (pressure and active tension, and their
time courses) are unknown to the filter. The force is a state, held over each frame and drifting as a
random walk (``reduced_force_system``): the prior of a slow load that holds a quasi-static displacement.
The two load patterns enter only the basis, as static-correction vectors, so that their static responses
are representable; ``static_capture`` reports how much of each the eigenmodes alone capture.

Measurements are displacements of boundary nodes, y = H V + v; H interpolates the model at the nodes
(EFGM unknowns are not nodal values). They enter once, through the update (the 2D study's "consistent"
formulation without an input: with no measured input there is no input noise to correlate).
"""

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

import meshfree
from meshfree.fibers import active_stress_load
from meshfree.fields import displacement_gradient
from meshfree.tracking import reduced
from studies.lv_tracking import truth as tracking_truth

METHODS = ("efgm", "fem_p1")
LABELS = {"efgm": "EFGM", "fem_p1": "P1"}
# the reduced bases compared: the study's (eigenmodes + the static corrections of the two load patterns) and
# the eigenmodes alone (what the filter recovers without knowing the load patterns); (label suffix, corrections)
VARIANTS = (("", True), ("_modes_only", False))


def model_scene(tcfg, cfg, mesh_size):
    """The compared model's scene on the phantom meshed at ``mesh_size``; its load is the unit pressure."""
    m, t = cfg["model"], tcfg["truth"]
    raw = tracking_truth.phantom_raw(tcfg, mesh_size, m["E_fiber"], m["E_cross"], m["nu"])
    raw["name"] = "lv_motion"
    raw["materials"][0]["density"] = m["density"]
    raw["dynamics"] = {"rayleigh": list(m["rayleigh"])}
    raw["constraints"] = [{"boundary": "base", "components": [2], "method": "penalty",
                           "alpha_factor": m["base_penalty"]},
                          {"boundary": "base", "components": [0, 1], "method": "penalty", "alpha": t["base_spring"]}]
    raw["discretization"] = {"efgm": {"quadrature": {"order": m["efgm_quadrature_order"]}}}
    return meshfree.Scene.from_dict(raw)


def load_patterns(scene, model):
    """(n, 2): the unit endocardial pressure and the unit active tension along the helix fibres."""
    geo = scene.domain
    mat = scene.raw["materials"][0]
    pts, w = geo.cell_quadrature(3)
    active = active_stress_load(model, pts, w, geo.fiber_directions(pts, mat["helix_endo"], mat["helix_epi"]))
    return np.column_stack([model.f, active])


def surface_nodes(geometry, names=("endo", "epi")):
    return np.unique(np.concatenate([geometry.facets[n].ravel() for n in names]))


def vertex_normals(geometry, nodes, names=("endo", "epi")):
    """Unit outward normals (len(nodes), 3) of the reference surfaces at nodes: area-weighted facet normals
    (the endocardium's pointing into the cavity, out of the wall)."""
    v = geometry.vertices
    acc = np.zeros_like(v)
    centre = v.mean(0)
    for name in names:
        tri = geometry.facets[name]
        nrm = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        t = geometry.transmural_coordinate(v[tri].mean(1))
        # orient out of the wall: epi away from the cavity (t grows), endo into it
        out = np.einsum("ij,ij->i", nrm, v[tri].mean(1) - centre) > 0
        flip = out != (t > 0.5)
        nrm[flip] *= -1
        for c in range(3):
            np.add.at(acc, tri[:, c], nrm)
    n = acc[nodes]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def rotation(normals):
    """Block-diagonal (3k, 3k) rotation to per-node (normal, tangent, tangent) components."""
    k = len(normals)
    a = np.where(np.abs(normals[:, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(normals, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    blocks = np.stack([normals, t1, t2], 1)                     # (k, 3, 3) rows n, t1, t2
    rows = np.repeat(np.arange(3 * k), 3)
    cols = (3 * np.arange(k)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, 1).ravel()
    return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * k, 3 * k))


class Recovery:
    """One method's model, reduced basis and filters.

    ``nodes``: the points where displacements are reported (the phantom's vertices); ``strain_points``:
    where strains are (the cell centroids)."""

    def __init__(self, tcfg, cfg, method, mesh_size, dt, n_modes=None, max_modes=0):
        self.method = method
        self.scene = model_scene(tcfg, cfg, mesh_size)
        self.geometry = self.scene.domain
        self.model = meshfree.backend(method).discretize(self.scene)
        mdl = self.model
        self.n = mdl.K.shape[0]
        self.Kt = (mdl.K + mdl.Kb).tocsr()
        self.loads = load_patterns(self.scene, mdl)
        self.dt = dt
        self.P_nodes = mdl.interpolation(self.geometry.vertices)
        self.G_strain = None
        self._bases = {}
        self._modes = None
        self.max_modes = int(max_modes)
        if n_modes is not None:
            self.set_basis(n_modes)

    def set_basis(self, n_modes, corrections=True):
        """Use the lowest ``n_modes`` eigenmodes plus (``corrections``) the two static corrections; one
        eigensolution for up to ``max_modes`` serves every count."""
        key = (int(n_modes), bool(corrections))
        if key not in self._bases:
            if self._modes is None or self._modes.shape[1] < n_modes:
                self._modes = reduced.lowest_modes(self.model.M, self.Kt, max(int(n_modes), self.max_modes))
            basis = reduced.modal_basis(self.model.M, self.Kt, int(n_modes), loads=self.loads if corrections else (),
                                        modes=self._modes)
            MPhi = np.asarray(self.model.M @ basis.Phi)
            D = MPhi.T @ MPhi
            self._bases[key] = (basis, reduced.reduced_force_system(basis, self.model.C, self.dt, 1.0),
                                sla.block_diag(D, D, basis.Phi.T @ basis.Phi))
        self.basis, self._unit_system, self._prior_unit = self._bases[key]

    def mode_period_ms(self, k):
        """The period 2 pi / omega of the k-th lowest eigenmode (1-based) of (K + K^b, M), undamped."""
        if self._modes is None or self._modes.shape[1] < k:
            self._modes = reduced.lowest_modes(self.model.M, self.Kt, max(int(k), self.max_modes))
        phi = self._modes[:, k - 1]
        return float(2 * np.pi / np.sqrt(phi @ (self.Kt @ phi)))

    def strain_points(self, points):
        """Gradient matrices at the points where strains are evaluated (the cell centroids)."""
        self.G_strain = [g.tocsr() for g in self.model.gradient(points)]

    @property
    def r(self):
        return self.basis.Phi.shape[1]

    def measurement_matrix(self, nodes, rotate=None):
        """H (3k, n) of the displacements at the phantom's vertices ``nodes``, rows node-major (x, y, z), or
        rotated by ``rotate`` (:func:`rotation`)."""
        P = self.model.interpolation(self.geometry.vertices[nodes])
        H = sp.kron(sp.csr_matrix(P), sp.identity(3), format="csr")
        return H if rotate is None else (rotate @ H).tocsr()

    def system(self, force_noise):
        """The reduced held-force system for the force random-walk variance ``force_noise`` (per frame, of
        each dof's force; kPa mm^2 squared): Q scales linearly, so it is computed once for 1."""
        s = self._unit_system
        return s._replace(Q=float(force_noise) * s.Q)

    def projected_prior(self, variance):
        """The prior covariance of frame 1 in the basis: the full ``variance * I`` on [V; V'; f] projected,
        blockdiag(Phi^T M M Phi, Phi^T M M Phi, Phi^T Phi) * variance (V = Phi q, q = Phi^T M V; g = Phi^T f),
        formed once per basis (:meth:`set_basis`)."""
        return float(variance) * self._prior_unit

    def filter(self, H, R, y, force_noise, initial_variance, loglik=False):
        """Filtered displacements (F, n) [, log-likelihood] of measurements y (F, m), from the projected prior
        of ``initial_variance`` at rest."""
        kf = reduced.ReducedKalman(self.basis, self.system(force_noise), H, R)
        out = kf.filter(y, np.zeros(kf.N), self.projected_prior(initial_variance), return_loglik=loglik)
        V, _ = reduced.to_full(self.basis, out[0])
        return (V, out[2]) if loglik else V

    def calibrate(self, H, R, y, grid, initial_variance):
        """(force noise of the largest log-likelihood over the grid, the log-likelihoods, whether it is an
        end of the grid: the maximum is then not bracketed)."""
        ll = []
        for s in grid:
            try:
                ll.append(self.filter(H, R, y, s, initial_variance, loglik=True)[1])
            except reduced.KalmanError:
                ll.append(-np.inf)
        if not np.any(np.isfinite(ll)):
            raise meshfree.NumericalError(f"{LABELS[self.method]}: the filter failed at every force noise of "
                                          "the calibration grid")
        best = int(np.argmax(ll))
        return float(grid[best]), ll, bool(best in (0, len(grid) - 1))

    def boundary_fit(self, H, y):
        """The noise-free model baseline: per frame the basis' least-squares fit to boundary data y (F, m),
        V = Phi (H Phi)^+ y (no dynamics, no noise): what the model can represent of the measured motion."""
        HP = np.asarray(H @ self.basis.Phi)
        coef, *_ = np.linalg.lstsq(HP, y.T, rcond=None)
        return (self.basis.Phi @ coef).T

    def at_nodes(self, V):
        """Displacements (F, nv, 3) at the phantom's vertices of model displacements V (F, n)."""
        return np.stack([self.P_nodes @ v.reshape(-1, 3) for v in np.atleast_2d(V)])

    def gradients(self, v):
        """Displacement gradients (m, 3, 3) at the strain points of one displacement v (n,)."""
        return displacement_gradient(self.G_strain, v)
