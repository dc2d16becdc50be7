"""A fast label-map B-mode simulator (the Burger 2013 / Salehi 2015 family), one frame per pose.

Along each scan line (an image column) it reflects at impedance changes, multiplies the
two-way transmission (bone and air leave a shadow), attenuates with depth and applies
time-gain compensation, and adds speckle from a complex scatterer field fixed to the tissue:
a random field in phantom coordinates sampled at the undeformed position of each pixel, so
the same pose gives the same speckle and a compressed image shows the same tissue moved.
Then a depth-dependent point-spread blur, the envelope, electronic noise, and log
compression. A frame of 300 x 160 pixels takes a few milliseconds on one core.

``probe: curvilinear`` (the paper's GE Vscan Air CL) renders along radial scan lines of a
convex array (:class:`liverfsm.fan.FanGeometry`) and scan-converts them into the same
Cartesian frame, black outside the fan: shadows fan out, lines spread apart with depth
(lateral resolution in mm coarsens away from the focus) and the face's edges couple last.
``elevation_fwhm_mm > 0`` integrates tissue over the elevational slab (three sub-planes at
Gauss-Hermite nodes of the elevation profile): vessels appear through partial volume and
the speckle decorrelates over the slab as the probe moves out of plane. Side-lobe clutter
fills the lumens, the skin's echoes reverberate, and grazing vessel walls cast edge shadows.
Every such knob states its source in docs/evaluation-notes.md ("The probe's image").

Tissue values: impedance and attenuation from the literature (the tissue table in docs/architecture.md);
the scattering amplitudes are relative to liver and tuned to look like axial liver scans.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter, gaussian_filter1d

from liverfsm.drivers.sim.deformation import drag_plane_offsets, undeformed_plane_yz
from liverfsm.drivers.sim.phantom import Phantom, Tissue
from liverfsm.drivers.sim.ultrasound_labels import visible_labels
from liverfsm.drivers.sim.ultrasound_params import TissueAcoustics, UltrasoundParams, default_acoustics
from liverfsm.geometry import T_probe_from_image

__all__ = ["TissueAcoustics", "UltrasoundParams", "UltrasoundSim", "UsStages", "default_acoustics", "visible_labels"]


@dataclass(slots=True)
class UsStages:
    """One frame's intermediate results, for tests and figures."""

    image: np.ndarray  # (rows, cols) uint8
    envelope: np.ndarray  # (rows, cols) float32, before log compression
    labels: np.ndarray  # (rows, cols) uint8 Tissue codes at the undeformed positions
    transmission: np.ndarray  # (rows, cols) two-way transmission product
    coupled: np.ndarray  # (cols,) bool: column in acoustic contact
    contact: bool


_TILE = (149, 151, 157)  # co-prime sides: the scatterer pattern repeats only every ~75 mm
_TILE_ARR = np.array(_TILE, dtype=np.int32)
_OFFSET = 8192.0  # keeps lattice indices positive (so truncation is floor) within float32 precision
_TEX_TILE = 40
_TEX_LATTICE_MM = 3.0


_LUMEN_CODES = (Tissue.IVC, Tissue.RHV, Tissue.MHV, Tissue.LHV, Tissue.PORTAL, Tissue.AORTA)
# three-point Gauss-Hermite rule for the mean over a Gaussian elevation profile
_SLAB_NODES = (-np.sqrt(3.0), 0.0, np.sqrt(3.0))
_SLAB_WEIGHTS = (1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0)
_FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))


class UltrasoundSim:
    """B-mode frames of one phantom; ``seed`` fixes speckle, noise and session appearance.

    The frame is computed along scan lines (the beam grid: one sample per ``spacing_mm[0]``
    along each line): a linear probe's lines are the image columns; a curvilinear probe's
    lines fan out from the apex and are scan-converted into the frame afterwards.
    """

    def __init__(self, phantom: Phantom, params: UltrasoundParams, seed: int) -> None:
        self.phantom = phantom
        self.params = params
        self.seed = int(seed)
        self.fan = params.fan
        rng = np.random.default_rng([self.seed, 5150])  # one stream, drawn in this order
        self._init_scatterers(rng)
        line_step_mm = self._init_beam_grid()
        self._init_acoustics()
        self._init_psf(line_step_mm)
        self._init_artefacts(rng)

    def _init_scatterers(self, rng: np.random.Generator) -> None:
        """The tissue's scatterer and texture fields, and the session's appearance (the stream's first draws)."""
        params = self.params
        # complex Gaussian scatterers on a periodic lattice (a field fixed to the tissue)
        re = rng.standard_normal(_TILE, dtype=np.float32)
        im = rng.standard_normal(_TILE, dtype=np.float32)
        self._scatter = (re + 1j * im).astype(np.complex64).reshape(-1)
        tex = gaussian_filter(rng.standard_normal((_TEX_TILE,) * 3), 1.5, mode="wrap")
        self._tex = (1.0 + params.texture * tex / tex.std()).clip(0.2, None).astype(np.float32).reshape(-1)
        # the session's appearance (fixed per seed, varies between sessions)
        self._gain_db = params.gain_db + rng.normal(0, params.gain_jitter_db) if params.gain_jitter_db else params.gain_db
        self._echo = max(0.3, 1.0 + rng.normal(0, params.echo_jitter)) if params.echo_jitter else 1.0
        self._psf = max(0.5, 1.0 + rng.normal(0, params.psf_jitter)) if params.psf_jitter else 1.0

    def _init_beam_grid(self) -> np.ndarray:
        """The image grid, the beam grid (a fan's lines and scan conversion) and the elevational
        slab; returns the lateral step between scan lines per row (mm)."""
        params = self.params
        rows, cols = params.shape
        self._rows, self._cols = rows, cols
        T = T_probe_from_image((rows, cols), params.spacing_mm)
        self._y = T[1, 0] * np.arange(cols) + T[1, 3]  # (cols,) probe-frame lateral
        self._z = T[2, 1] * np.arange(rows) + T[2, 3]  # (rows,) depth
        s_row, s_col = params.spacing_mm
        self._depth = self._z  # (rows,) depth along each scan line of the beam grid's samples
        # the beam grid: (samples, lines) probe-frame positions, the lateral step of each row
        if self.fan is None:
            self._n_lines = cols
            self._beam_y, self._beam_z = self._y[None, :], self._z[:, None]
            line_step_mm = np.full(rows, s_col)
            self._sag_mm = np.zeros(cols, np.float32)
        else:
            fan = self.fan
            self._n_lines = params.fan_lines
            self._beam_y, self._beam_z = fan.beam_yz(rows, self._n_lines, s_row)
            dphi = np.radians(fan.angle_deg) / self._n_lines
            line_step_mm = (fan.radius_mm + self._depth) * dphi
            phi = fan.line_angles_rad(self._n_lines)
            self._sag_mm = (fan.radius_mm * (1.0 - np.cos(phi))).astype(np.float32)  # face edges curve up
            self._map_line, self._map_sample = fan.scan_conversion_maps((rows, cols), params.spacing_mm, self._n_lines, s_row)
            self._fan_mask = fan.mask((rows, cols), params.spacing_mm)
            y, z = fan.pixel_yz((rows, cols), params.spacing_mm)
            beyond = np.hypot(y, z + fan.radius_mm) > fan.radius_mm + fan.depth_mm
            # outside the fan: nothing below the beam's end, "no tissue in the way" above it
            self._outside_label = np.where(beyond, np.uint8(Tissue.AIR), np.uint8(Tissue.GEL))
        # elevational slab: sub-plane offsets (rows, 1) per node, thinnest at the elevation focus
        if params.elevation_fwhm_mm > 0:
            fwhm = np.sqrt(params.elevation_fwhm_mm**2 + (params.elevation_spread * (self._depth - params.elevation_focus_mm)) ** 2)
            sigma = fwhm / _FWHM_PER_SIGMA
            self._slab = [(np.float32(w), (c * sigma).astype(np.float32)[:, None] if c else None) for c, w in zip(_SLAB_NODES, _SLAB_WEIGHTS)]
        else:
            self._slab = [(np.float32(1.0), None)]
        return line_step_mm

    def _init_acoustics(self) -> None:
        """Acoustic look-up tables by tissue code."""
        params = self.params
        n = 256
        self._Z = np.ones(n, np.float32) * 1.6
        self._alpha = np.zeros(n, np.float32)
        self._mu = np.zeros(n, np.float32)
        for name, a in params.acoustics.items():
            code = int(Tissue[name])
            self._Z[code], self._alpha[code], self._mu[code] = a.impedance, a.attenuation, a.scatter
        self._lumen = np.zeros(n, bool)
        self._lumen[list(_LUMEN_CODES)] = True

    def _init_psf(self, line_step_mm: np.ndarray) -> None:
        """The point spread in beam-grid samples and the speckle's normalisation."""
        params = self.params
        s_row, s_col = params.spacing_mm
        # point spread in beam-grid samples: axial, and lateral widening away from the focus
        self._sig_ax = params.psf_axial_mm * self._psf / s_row
        w = np.clip(np.abs(self._depth - params.focus_depth_mm) / params.focus_depth_mm, 0.0, 1.0)
        lat_mm = (params.psf_lateral_mm + (params.psf_lateral_far_mm - params.psf_lateral_mm) * w) * self._psf
        sig_lines = lat_mm / line_step_mm
        if self.fan is None:
            sig_near, sig_far = params.psf_lateral_mm * self._psf / s_col, params.psf_lateral_far_mm * self._psf / s_col
            blend = w
        else:  # per row, the blend of two blurs whose variance matches the row's beam width
            sig_near, sig_far = float(sig_lines.min()), float(sig_lines.max())
            blend = np.clip((sig_lines**2 - sig_near**2) / max(sig_far**2 - sig_near**2, 1e-9), 0.0, 1.0)
        self._sig_lat = (sig_near, sig_far)
        self._blend = blend.astype(np.float32)[:, None]
        self._sig_side = float(params.sidelobe_width_mm / np.median(line_step_mm))
        lin_near, lin_far = params.psf_lateral_mm * self._psf / s_col, params.psf_lateral_far_mm * self._psf / s_col
        lattice_per_px = max(1.0, params.speckle_lattice_mm / min(s_row, s_col))
        self._speckle_norm = np.float32(np.sqrt(4 * np.pi * self._sig_ax * lin_near) / (np.sqrt(np.pi) / 2))
        self._speckle_norm /= np.float32(lattice_per_px)  # duplicated lattice points add coherently
        # blending two lateral blurs changes the speckle's variance with depth; undo it per row
        v_near, v_far = 1.0 / lin_near, 1.0 / lin_far
        v_cross = np.sqrt(2.0) / np.sqrt(lin_near**2 + lin_far**2)
        var = (1 - w) ** 2 * v_near + w**2 * v_far + 2 * w * (1 - w) * v_cross
        self._row_norm = np.sqrt(v_near / var).astype(np.float32)[:, None]
        self._side_scale = np.float32(0.0)
        if self.fan is not None or params.sidelobe_db > -100 or self._elevation_lattice():
            self._calibrate_speckle()

    def _init_artefacts(self, rng: np.random.Generator) -> None:
        """Time-gain compensation and the probe's fixed artefacts (the stream's last draws)."""
        params = self.params
        rows, n_lines = self._rows, self._n_lines
        s_row = params.spacing_mm[0]
        # time-gain compensation (two-way), per row
        f = params.frequency_mhz
        self._tgc_db = (2.0 * params.tgc_db_per_cm_mhz * f * self._depth / 10.0).astype(np.float32)[:, None]
        self._att_per_row = np.float32(2.0 * f * s_row / 10.0)  # dB per unit alpha per row
        # fixed per-probe artefacts: near-field haze and lateral banding
        hz = rng.standard_normal((rows, n_lines, 2)).astype(np.float32)
        haze = gaussian_filter1d(gaussian_filter1d(hz, 1.5, axis=0), 3.0, axis=1)
        haze = haze / haze.std()
        self._clutter = (
            params.clutter * np.exp(-self._depth / params.clutter_depth_mm)[:, None] * (haze[..., 0] + 1j * haze[..., 1])
        ).astype(np.complex64)
        band = gaussian_filter1d(rng.standard_normal(n_lines), 8.0)
        band = band / (band.std() + 1e-12) * params.banding_db
        self._band = (10.0 ** (band / 20.0)).astype(np.float32)[None, :]
        # a bank of complex noise; each frame reads it at a pose-seeded offset
        bank = rng.standard_normal((2, rows * n_lines * 4), dtype=np.float32)
        self._noise_bank = (bank[0] + 1j * bank[1]).astype(np.complex64) * np.float32(
            10.0 ** (params.noise_db / 20.0) / np.sqrt(2.0)
        )

    def _elevation_lattice(self) -> bool:
        return self.params.speckle_elevation_mm > self.params.speckle_lattice_mm

    def _calibrate_speckle(self) -> None:
        """Per-row speckle gain measured once, so that homogeneous liver keeps the linear probe's level.

        Scan lines of a fan sample the scatterer lattice ever more sparsely with depth, and the
        elevation interpolation and side lobes change the speckle's variance: instead of a
        formula, the frame's own sampling and filters are run on a homogeneous field and
        matched to the linear thin-plane frame's mean envelope (the formula's level, which
        ``liver_grey`` was set against).
        """
        sig_ax = self._sig_ax
        # the reference: the linear thin-plane formula on the image grid
        y, z = np.broadcast_arrays(self._y[None, :], self._z[:, None])
        ref_pts = np.stack([np.full(y.shape, 5.0), y, z], axis=-1).astype(np.float32)
        q = (ref_pts * np.float32(1.0 / self.params.speckle_lattice_mm) + np.float32(_OFFSET)).astype(np.int32) % _TILE_ARR
        ref = self._scatter[(q[..., 0] * _TILE[1] + q[..., 1]) * _TILE[2] + q[..., 2]] * self._speckle_norm
        ref = gaussian_filter1d(ref, sig_ax, axis=0, truncate=2.5)
        s_col = self.params.spacing_mm[1]
        lin = [gaussian_filter1d(ref, v * self._psf / s_col, axis=1, truncate=2.5) for v in (self.params.psf_lateral_mm, self.params.psf_lateral_far_mm)]
        w = np.clip(np.abs(self._depth - self.params.focus_depth_mm) / self.params.focus_depth_mm, 0.0, 1.0)[:, None]
        target = float(np.abs((lin[0] + (lin[1] - lin[0]) * w) * self._row_norm).mean())
        # this frame's sampling and filters on the same field
        pts = np.stack(np.broadcast_arrays(np.zeros_like(self._beam_y * self._beam_z) + 5.0, self._beam_y, self._beam_z), axis=-1)
        scat = self._scatter_at(pts.astype(np.float32))
        self._row_norm = np.ones((len(self._depth), 1), np.float32)
        main, side = self._lateral_psf(gaussian_filter1d(scat, sig_ax, axis=0, truncate=2.5))
        mean_main = gaussian_filter1d(np.abs(main).mean(axis=1), 8.0, mode="nearest")
        self._row_norm = (target / np.maximum(mean_main, 1e-12)).astype(np.float32)[:, None]
        self._speckle_norm = np.float32(1.0)
        if self.params.sidelobe_db > -100:
            ratio = float(np.abs(main).mean() / max(np.abs(side).mean(), 1e-12))
            self._side_scale = np.float32(10.0 ** (self.params.sidelobe_db / 20.0) * ratio)

    def _lateral_psf(self, sig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The main lobe (widening away from the focus, variance-normalised per row) and the side-lobe pedestal."""
        near = gaussian_filter1d(sig, self._sig_lat[0], axis=1, truncate=2.5)
        far = gaussian_filter1d(sig, self._sig_lat[1], axis=1, truncate=2.5)
        main = (near + (far - near) * self._blend) * self._row_norm
        if self.params.sidelobe_db <= -100:
            return main, None
        return main, gaussian_filter1d(sig, self._sig_side, axis=1, truncate=2.5) * self._row_norm

    def _scatter_at(self, pts: np.ndarray) -> np.ndarray:
        """The complex scatterer field at phantom points (..., 3).

        With ``speckle_elevation_mm`` the lattice along phantom x (the slab's normal for an
        unyawed probe) is coarser and linearly interpolated, so the speckle decorrelates
        gradually over the slab when the probe moves out of plane (Tuthill et al. 1998).
        """
        p = self.params
        q = (pts * np.float32(1.0 / p.speckle_lattice_mm) + np.float32(_OFFSET)).astype(np.int32)
        q %= _TILE_ARR
        a, b, c = _TILE
        if not self._elevation_lattice():
            return self._scatter[(q[..., 0] * b + q[..., 1]) * c + q[..., 2]]
        fx = pts[..., 0] * np.float32(1.0 / p.speckle_elevation_mm) + np.float32(_OFFSET)
        ix = fx.astype(np.int32)
        frac = fx - ix
        rest = q[..., 1] * c + q[..., 2]
        s0 = self._scatter[(ix % a) * (b * c) + rest]
        s1 = self._scatter[((ix + 1) % a) * (b * c) + rest]
        norm = 1.0 / np.sqrt((1.0 - frac) ** 2 + frac**2)
        return (s0 * ((1.0 - frac) * norm) + s1 * (frac * norm)).astype(np.complex64)

    # -- geometry -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return (self._rows, self._cols)

    @property
    def spacing_mm(self) -> tuple[float, float]:
        return tuple(self.params.spacing_mm)  # type: ignore[return-value]

    def _undeformed_probe_yz(self, force_n: float) -> tuple[np.ndarray, np.ndarray]:
        return undeformed_plane_yz(self._y[None, :], self._z[:, None], force_n, self.params.deformation)

    def pixel_points_phantom_mm(
        self, T_phantom_from_probe: np.ndarray, force_n: float, drag_probe_mm: tuple[float, float] = (0.0, 0.0)
    ) -> np.ndarray:
        """(rows, cols, 3): where each pixel's tissue sits in the undeformed phantom frame.

        ``drag_probe_mm``: the tissue drag at the face (probe x, y; deformation.DragParams).
        """
        y, z = self._y[None, :], self._z[:, None]
        py, pz = self._undeformed_probe_yz(force_n)
        return _plane_points(T_phantom_from_probe, py, pz, drag_plane_offsets(y, z, drag_probe_mm, self.params.deformation))

    # -- rendering ------------------------------------------------------------------------
    def render(
        self,
        T_phantom_from_probe: np.ndarray,
        force_n: float,
        with_labels: bool = False,
        drag_probe_mm: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """uint8 B-mode frame (rows, cols) and, if asked, its Tissue-code label frame."""
        st = self.render_stages(T_phantom_from_probe, force_n, drag_probe_mm)
        return st.image, (st.labels if with_labels else None)

    def render_stages(
        self, T_phantom_from_probe: np.ndarray, force_n: float, drag_probe_mm: tuple[float, float] = (0.0, 0.0)
    ) -> UsStages:
        """The frame and its intermediate results (envelope before log compression, ...).

        ``coupled`` is per scan line (the columns of a linear probe, the fan's lines of a
        curvilinear one); the other stages are frames of the image's shape.
        """
        p = self.params
        rows, n_lines = self._rows, self._n_lines
        T = np.asarray(T_phantom_from_probe, dtype=float)
        pts, labels, gel, gap_mm, frac, coupled = self._coupling(T, force_n, drag_probe_mm)
        contact = bool(force_n >= p.contact_force_n and coupled.any())
        if not contact:
            z = np.zeros((rows, self._cols), np.float32)
            return UsStages(np.zeros((rows, self._cols), np.uint8), z, np.zeros((rows, self._cols), np.uint8), z, coupled, False)
        mu, refl, refl2, alpha = self._slab_acoustics(T, pts, labels, gel)
        # two-way transmission through the interfaces above (an echo at row i is seen through them)
        trans = np.cumprod(1.0 - refl2, axis=0, dtype=np.float32)
        trans[1:] = trans[:-1].copy()
        trans[0] = 1.0
        att_db = np.cumsum(alpha, axis=0, dtype=np.float32) * self._att_per_row
        if p.edge_shadow_db_per_mm > 0:
            att_db += self._edge_shadow_db(labels)
        amp = trans * np.exp(np.float32(np.log(10) / 20) * (self._tgc_db - att_db))
        if p.reverberation > 0:
            refl = refl + self._reverberation(refl)
        # speckle: the scatterer field at the undeformed tissue positions
        scat = self._scatter_at(pts)
        if p.texture > 0:
            mu = mu * self._texture(pts)
        sig = (scat * (mu * self._speckle_norm) + np.float32(p.reflection_gain) * refl) * amp
        # point-spread: axial, then lateral widening away from the focus, plus the side lobes
        sig = gaussian_filter1d(sig, self._sig_ax, axis=0, truncate=2.5)
        main, side = self._lateral_psf(sig)
        sig = main if side is None else main + side * self._side_scale
        # coupling: weak at light force, weaker where the face stands off the skin, none in uncoupled lines
        loss_db = p.weak_coupling_db * (1.0 - frac)
        if p.gap_coupling_db > 0:
            excess = np.clip((gap_mm - self._sag_mm * frac) / max(p.gel_mm, 1e-6), 0.0, 1.0)
            loss_db = loss_db + p.gap_coupling_db * excess
        couple = (10.0 ** (-np.asarray(loss_db, np.float32) / np.float32(20.0))).astype(np.float32)
        couple_line = np.broadcast_to(couple, (n_lines,))[None, :]
        sig = sig * (self._band * couple_line * coupled[None, :].astype(np.float32))
        sig = sig + self._clutter * couple_line + self._noise(T, force_n)
        if self.fan is not None:  # scan conversion into the Cartesian frame, of the I/Q data (keeps speckle Rayleigh)
            iq = self._to_frame(np.ascontiguousarray(sig, np.complex64).view(np.float32).reshape(rows, n_lines, 2), cv2.INTER_LINEAR, 0.0)
            sig = iq[..., 0] + 1j * iq[..., 1]
            trans = self._to_frame(trans, cv2.INTER_LINEAR, 0.0)
            labels = np.where(self._fan_mask, self._to_frame(labels, cv2.INTER_NEAREST, 0), self._outside_label)
        env = np.abs(sig).astype(np.float32)
        return UsStages(self._display(env), env, labels, trans, coupled, True)

    def _coupling(
        self, T: np.ndarray, force_n: float, drag_probe_mm: tuple[float, float]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        """The beam grid's tissue at this pose and force, and which scan lines couple.

        Leading air under the face is gel if the gap is small, else the line is uncoupled; the
        skin wraps a convex face as the force rises, so its edges (sag_mm up) couple last.
        Returns (points, labels, gel mask, gap per line (mm), coupling fraction, coupled lines).
        """
        p = self.params
        rows = self._rows
        py, pz = undeformed_plane_yz(self._beam_y, self._beam_z, force_n, p.deformation)
        pts = _plane_points(T, py, pz, drag_plane_offsets(self._beam_y, self._beam_z, drag_probe_mm, p.deformation))
        labels = self.phantom.tissue.lookup(pts)
        solid = labels != Tissue.AIR
        first = np.where(solid.any(axis=0), solid.argmax(axis=0), rows)
        gap_mm = first * np.float32(p.spacing_mm[0])
        frac = float(np.clip((force_n - p.contact_force_n) / max(p.full_coupling_force_n - p.contact_force_n, 1e-6), 0, 1))
        coupled = gap_mm <= p.gel_mm + self._sag_mm * np.float32(frac)
        lead = np.arange(rows)[:, None] < first[None, :]
        gel = lead & coupled[None, :]
        labels = np.where(gel, np.uint8(Tissue.GEL), labels)
        return pts, labels, gel, gap_mm, frac, coupled

    def _slab_acoustics(
        self, T: np.ndarray, pts: np.ndarray, labels: np.ndarray, gel: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The elevational slab: acoustic properties averaged over its sub-planes
        (scatter, reflection, squared reflection, attenuation)."""
        mu = np.zeros(labels.shape, np.float32)
        refl = np.zeros(labels.shape, np.float32)
        refl2 = np.zeros(labels.shape, np.float32)
        alpha = np.zeros(labels.shape, np.float32)
        x_axis = T[:3, 0].astype(np.float32)
        for weight, offset in self._slab:
            lab = labels if offset is None else np.where(gel, np.uint8(Tissue.GEL), self.phantom.tissue.lookup(pts + offset[..., None] * x_axis))
            Z = self._Z[lab]
            r = np.zeros(lab.shape, np.float32)
            r[1:] = np.abs(Z[1:] - Z[:-1]) / (Z[1:] + Z[:-1])
            mu += weight * self._mu[lab]
            refl += weight * r
            refl2 += weight * (r * r)
            alpha += weight * self._alpha[lab]
        mu *= np.float32(self._echo)
        return mu, refl, refl2, alpha

    def _display(self, env: np.ndarray) -> np.ndarray:
        """Log compression of the envelope into the display window (uint8)."""
        p = self.params
        dr = p.dynamic_range_db
        level = 20.0 * np.log10(env + np.float32(1e-6)) + np.float32(self._gain_db)
        if p.display_smoothing_px > 0:
            level = gaussian_filter(level, p.display_smoothing_px, truncate=2.0)
        img = (level / dr + np.float32(p.liver_grey)) * np.float32(255.0)
        image = np.clip(img, 0, 255).astype(np.uint8)
        if self.fan is not None:
            image[~self._fan_mask] = 0
        return image

    def _to_frame(self, beam: np.ndarray, interpolation: int, outside: float) -> np.ndarray:
        """Scan-convert beam-grid data (samples, lines) into the Cartesian frame (rows, cols)."""
        return cv2.remap(beam, self._map_line, self._map_sample, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=outside)

    def _edge_shadow_db(self, labels: np.ndarray) -> np.ndarray:
        """Refraction shadow below a vessel's lateral walls (dB, cumulative along each line).

        A beam that runs along a lumen's side (grazing the curved wall) is refracted and
        defocused; its samples are those of the lumen whose neighbouring line is not lumen.
        A beam crossing the wall steeply meets one or two such samples, a tangent one many.
        """
        lumen = self._lumen[labels]
        edge = lumen & ~(np.roll(lumen, 1, axis=1) & np.roll(lumen, -1, axis=1))
        run_mm = np.cumsum(edge, axis=0, dtype=np.float32) * np.float32(self.params.spacing_mm[0])
        return np.minimum(run_mm * np.float32(self.params.edge_shadow_db_per_mm), np.float32(self.params.edge_shadow_max_db))

    def _reverberation(self, refl: np.ndarray) -> np.ndarray:
        """Multiples of the near-field interfaces (skin, fat) at twice and three times their depth."""
        p = self.params
        near = refl * (self._depth < p.reverberation_depth_mm).astype(np.float32)[:, None]
        rev = np.zeros_like(refl)
        rows = refl.shape[0]
        for n in (2, 3):
            m = (rows + n - 1) // n
            rev[: n * m : n] += np.float32(p.reverberation ** (n - 1)) * near[:m]
        return rev

    def _texture(self, pts: np.ndarray) -> np.ndarray:
        """Smooth multiplicative echogenicity variation fixed to the tissue (a coarse periodic field)."""
        q = (pts * np.float32(1.0 / _TEX_LATTICE_MM) + np.float32(_OFFSET)).astype(np.int32) % _TEX_TILE
        flat = (q[..., 0] * _TEX_TILE + q[..., 1]) * _TEX_TILE + q[..., 2]
        return self._tex[flat]

    def _noise(self, T: np.ndarray, force_n: float) -> np.ndarray:
        """Electronic noise, seeded by the pose: the same pose and force give the same frame."""
        key = zlib.crc32(np.round(T[:3, :], 4).tobytes() + np.float64(round(force_n, 3)).tobytes())
        n = self._rows * self._n_lines
        start = int(np.random.default_rng([self.seed, key]).integers(0, self._noise_bank.size - n))
        return self._noise_bank[start : start + n].reshape(self._rows, self._n_lines)


def _plane_points(
    T_phantom_from_probe: np.ndarray, py: np.ndarray, pz: np.ndarray, drag: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """(..., 3) phantom points of probe-plane points (x = 0, y = py, z = pz), moved back by the tissue drag (dx, dy)."""
    T = np.asarray(T_phantom_from_probe, dtype=np.float32)
    px = None
    if drag is not None:
        px, py = drag[0], py + drag[1]
    out = np.empty((*np.broadcast_shapes(py.shape, pz.shape), 3), np.float32)
    for k in range(3):
        out[..., k] = py * T[k, 1] + pz * T[k, 2] + T[k, 3]
        if px is not None:
            out[..., k] += px * T[k, 0]
    return out
