"""MuJoCo Warp engine: `nworld` copies of one G1 model stepped together on a Warp device.

The GPU backend (`--backend warp`, the optional `falldata[gpu]` extra). One MuJoCo Warp model
and data hold every world; a control step runs `substeps` physics steps with `ctrl` held (the
position PD is inside MuJoCo, as on the CPU path) and, after each, copies what the damage
measures need into per-substep buffers on the device: contact forces in the world frame
(mujoco_warp's own pyramid decoding), the contacts' geoms and worlds, `qfrc_constraint`,
`cfrc_int` and `sensordata`. On a CUDA device those substeps are captured once as a CUDA graph
and replayed; on Warp's CPU device (tests, development) they run as plain launches.

Per-world model values (factor edits, domain randomisation, PD gains) are the model fields
named in `per_world_fields`, expanded to one row per world (`world_fields`). MuJoCo Warp keeps
some fields shared by all worlds (`SHARED_ONLY_FIELDS`: the geoms' collision masks and the
heightfield data); `set_world_model` refuses a world model whose values of those differ from
the engine's, rather than simulating another scene.

What differs from the CPU engine (README "GPU backend"): float32 arithmetic, results that are
not bit-reproducible across runs (atomic reductions), meshes collide as convex hulls (as on the
CPU) with MuJoCo Warp's own collision routines, and fixed contact / constraint buffers
(`nconmax_per_world`, `njmax`): a step that overflows them raises instead of dropping contacts.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import mujoco
import numpy as np

from falldata.errors import FalldataError

if TYPE_CHECKING:
    import torch

#: Where Warp keeps its compiled kernels: a project folder, so that reruns skip the ~2 min
#: compile on the CPU device. FALLDATA_WARP_CACHE overrides it.
KERNEL_CACHE_DIR = Path(os.environ.get("FALLDATA_WARP_CACHE", Path(__file__).resolve().parents[2] / ".cache" / "warp"))
INSTALL_HINT = "install the GPU extra: pip install 'falldata[gpu]' (mujoco-warp, warp-lang)"
#: Model fields MuJoCo Warp holds once for all worlds (no per-world rows).
SHARED_ONLY_FIELDS = ("geom_contype", "geom_conaffinity", "hfield_data")


def import_warp():
    """(warp, mujoco_warp), with Warp's kernel cache in KERNEL_CACHE_DIR; a FalldataError naming
    the extra when it is not installed."""
    try:
        import warp as wp
        if not getattr(wp, "_falldata_ready", False):      # before mujoco_warp's import initialises Warp
            wp.config.kernel_cache_dir = str(KERNEL_CACHE_DIR)
            wp.config.quiet = True
            wp._falldata_ready = True
        import mujoco_warp as mjw
    except ImportError as error:
        raise FalldataError(f"--backend warp: {error.name} is missing; {INSTALL_HINT}") from None
    wp.init()
    return wp, mjw


def default_device() -> str:
    """"cuda:0" when Warp sees a CUDA device, else "cpu"."""
    wp, _ = import_warp()
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"


@dataclass(frozen=True)
class WarpConfig:
    """The Warp engine's device and buffer sizes."""

    device: str | None = None           # None: default_device()
    nconmax_per_world: int = 96         # contacts allocated per world (all worlds share the pool)
    njmax: int = 800                    # constraint rows per world (no world may exceed it)
    graph: bool = True                  # capture the substeps as a CUDA graph on a CUDA device


# Overflow bits (mujoco_warp.OverflowType) that mean a buffer was too small; the solver's
# iteration-limit bits are not overflows.
_BUFFER_OVERFLOWS = ("NEFC", "NJMAX_NNZ", "BROADPHASE", "NARROWPHASE", "CCD", "HFIELD", "CONTACT_MATCH",
                     "NVMAX", "EPA_HORIZON", "TACTILE")


@dataclass(frozen=True, eq=False)
class SubstepRecord:
    """What the last control step's substeps left on the device (torch views, float32 / int32).

    S substeps, W worlds, C = the engine's contact capacity (all worlds together).
    """

    sensordata: "torch.Tensor"          # [S, W, nsensordata]
    cfrc_int: "torch.Tensor"            # [S, W, nbody, 6] (torque, force) each body gets from its parent
    qfrc_constraint: "torch.Tensor"     # [S, W, nv]
    contact_force: "torch.Tensor"       # [S, C, 6] contact frame (normal, 2 tangents, 3 torques); rows >= ncontact are stale
    contact_frame: "torch.Tensor"       # [S, C, 3, 3] rows: normal (geom 1 -> geom 2), tangent 1, tangent 2
    contact_geom: "torch.Tensor"        # [S, C, 2]
    contact_world: "torch.Tensor"       # [S, C]
    ncontact: "torch.Tensor"            # [S] contacts in use (all worlds)


class WarpEngine:
    """`nworld` worlds of `model` on a Warp device; state, controls and per-world fields as torch views.

    Lifecycle: build once (the first step compiles Warp's kernels, cached in KERNEL_CACHE_DIR),
    then per episode `set_world_model` / `set_state`, per control step write `ctrl` and call
    `step`, which returns the substeps' SubstepRecord and raises on a buffer overflow.
    """

    def __init__(self, model: mujoco.MjModel, nworld: int, per_world_fields: Sequence[str] = (),
                 config: WarpConfig = WarpConfig(), substeps: int = 4, ctrl_per_substep: bool = False):
        """`ctrl_per_substep`: each substep s takes its controls from `ctrl_substeps[s]` (an action
        latency that lands mid-step); otherwise `ctrl` is held over the substeps."""
        wp, mjw = import_warp()
        import torch
        from mujoco_warp._src import support

        self._wp, self._mjw, self._support, self._torch = wp, mjw, support, torch
        self.host_model, self.nworld, self.substeps, self.config = model, int(nworld), int(substeps), config
        self.device = config.device or default_device()
        bad = [f for f in per_world_fields if f in SHARED_ONLY_FIELDS]
        if bad:
            raise FalldataError(f"MuJoCo Warp keeps {bad} shared by all worlds: they cannot be per-world fields")
        self.per_world_fields = tuple(per_world_fields)
        self._shared_values = {f: getattr(model, f).copy() for f in SHARED_ONLY_FIELDS}
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(model)
            self.m.opt.warn_overflow = 0                     # `step` raises instead of printing
            data = mujoco.MjData(model)
            mujoco.mj_forward(model, data)
            self.d = mjw.put_data(model, data, nworld=self.nworld, nconmax=config.nconmax_per_world,
                                  njmax=config.njmax)
            for name in self.per_world_fields:
                self._expand(name)
            self._contact_ids = wp.array(np.arange(self.d.naconmax, dtype=np.int32), dtype=int)
            self._buffers = self._substep_buffers()
            self._ctrl_sub = (wp.zeros((self.substeps, self.nworld, model.nu), dtype=float)
                              if ctrl_per_substep else None)
        self._graph = None
        view = wp.to_torch
        self.qpos, self.qvel, self.ctrl = view(self.d.qpos), view(self.d.qvel), view(self.d.ctrl)
        self.qacc_warmstart, self.time = view(self.d.qacc_warmstart), view(self.d.time)
        self.subtree_com = view(self.d.subtree_com)         # [W, nbody, 3], of the state before the last substep
        self.world_fields = {name: view(getattr(self.m, name)) for name in self.per_world_fields}
        # MuJoCo Warp computes the poses of world-body (static) geoms once, in put_data: a world's
        # own geom_pos / geom_quat of such a geom (e.g. a placed trip box) must also be written into
        # its geom_xpos / geom_xmat.
        static = (model.body_weldid[model.geom_bodyid] == 0) & (model.body_mocapid[model.body_rootid[model.geom_bodyid]] == -1)
        self._static_geoms = np.flatnonzero(static)
        self._geom_xpos, self._geom_xmat = view(self.d.geom_xpos), view(self.d.geom_xmat)
        self.ctrl_substeps = view(self._ctrl_sub) if ctrl_per_substep else None    # [S, W, nu]
        # The substep buffers as torch views: what `step` returns, never copied.
        views = {name: view(array) for name, array in self._buffers.items()}
        views["ncontact"] = views["ncontact"].reshape(self.substeps)
        self.record = SubstepRecord(**views)
        self._overflow_bits = sum(int(getattr(mjw.OverflowType, n)) for n in _BUFFER_OVERFLOWS
                                  if hasattr(mjw.OverflowType, n))

    # -- setup -------------------------------------------------------------------------------------
    def _expand(self, name: str) -> None:
        """Give model field `name` one row per world (MuJoCo Warp indexes rows by world id)."""
        wp = self._wp
        array = getattr(self.m, name)
        if array.ndim == 0 or array.shape[0] != 1:
            raise FalldataError(f"model field {name} is not batched per world in MuJoCo Warp")
        host = array.numpy()
        rows = np.repeat(host, self.nworld, axis=0)
        setattr(self.m, name, wp.array(rows, dtype=array.dtype, device=self.device))

    def _recorded(self) -> dict:
        """The Data arrays each substep copies out, by SubstepRecord field (contact_force apart)."""
        d = self.d
        return {"sensordata": d.sensordata, "cfrc_int": d.cfrc_int, "qfrc_constraint": d.qfrc_constraint,
                "contact_frame": d.contact.frame, "contact_geom": d.contact.geom,
                "contact_world": d.contact.worldid, "ncontact": d.nacon}

    def _substep_buffers(self) -> dict:
        """One [S, ...] device array per recorded quantity; substep s writes row s."""
        wp, S = self._wp, self.substeps
        out = {name: wp.empty((S, *array.shape), dtype=array.dtype) for name, array in self._recorded().items()}
        out["contact_force"] = wp.zeros((S, self.d.naconmax), dtype=wp.spatial_vector)
        return out

    # -- per episode -------------------------------------------------------------------------------
    def check_shared(self, model: mujoco.MjModel) -> None:
        """Refuse a world model whose values of SHARED_ONLY_FIELDS differ from the engine's."""
        for name, value in self._shared_values.items():
            if not np.array_equal(getattr(model, name), value):
                raise FalldataError(f"MuJoCo Warp shares {name} across worlds: this world's scene "
                                    f"(e.g. a foot-trip heightfield) differs from the engine's")

    def set_world_model(self, worlds: Sequence[int], models: Sequence) -> None:
        """Per-world field values into world `worlds[i]`, one upload per field: `models[i]` is
        an MjModel (checked with check_shared) or a {field: value} mapping of the per-world fields."""
        torch = self._torch
        if len(worlds) == 0:
            return
        values = []
        for model in models:
            if isinstance(model, mujoco.MjModel):
                self.check_shared(model)
                model = {name: getattr(model, name) for name in self.per_world_fields}
            values.append(model)
        index = torch.as_tensor(np.asarray(worlds, dtype=np.int64), device=self.qpos.device)
        for name, view in self.world_fields.items():
            rows = np.stack([np.asarray(v[name], dtype=np.float64) for v in values])
            view[index] = torch.as_tensor(rows.reshape(len(models), *view.shape[1:]), dtype=view.dtype,
                                          device=view.device)
        moved = {"geom_pos", "geom_quat"} & set(self.world_fields)
        if moved and len(self._static_geoms):
            geoms = self._static_geoms
            pos = np.stack([np.asarray(v["geom_pos"] if "geom_pos" in v else self.host_model.geom_pos)[geoms]
                            for v in values])
            quat = np.stack([np.asarray(v["geom_quat"] if "geom_quat" in v else self.host_model.geom_quat)[geoms]
                             for v in values])
            xmat = np.zeros((len(values), len(geoms), 9))
            for w, q in enumerate(quat):
                for g, qq in enumerate(q):
                    mujoco.mju_quat2Mat(xmat[w, g], qq)
            sel = (index[:, None], torch.as_tensor(geoms, device=index.device)[None, :])
            self._geom_xpos[sel] = torch.as_tensor(pos, dtype=self._geom_xpos.dtype, device=self._geom_xpos.device)
            self._geom_xmat[sel] = torch.as_tensor(xmat.reshape(len(values), len(geoms), 3, 3),
                                                   dtype=self._geom_xmat.dtype, device=self._geom_xmat.device)

    def set_state(self, worlds: Sequence[int], qpos: np.ndarray, qvel: np.ndarray, time_s: np.ndarray | None = None) -> None:
        """qpos [k, nq], qvel [k, nv] into `worlds`; the solver's warm start is cleared (as
        mj_resetData does before mj_setState on the CPU path)."""
        torch = self._torch
        if len(worlds) == 0:
            return
        index = torch.as_tensor(np.asarray(worlds, dtype=np.int64), device=self.qpos.device)
        self.qpos[index] = torch.as_tensor(np.asarray(qpos), dtype=self.qpos.dtype, device=self.qpos.device)
        self.qvel[index] = torch.as_tensor(np.asarray(qvel), dtype=self.qvel.dtype, device=self.qvel.device)
        self.qacc_warmstart[index] = 0.0
        self.time[index] = 0.0 if time_s is None else torch.as_tensor(np.asarray(time_s), dtype=self.time.dtype,
                                                                          device=self.time.device)

    # -- per control step --------------------------------------------------------------------------
    def _substeps(self) -> None:
        wp, mjw, d, m, b = self._wp, self._mjw, self.d, self.m, self._buffers
        sources = self._recorded()
        for s in range(self.substeps):
            if self._ctrl_sub is not None:
                wp.copy(d.ctrl, self._ctrl_sub[s])
            mjw.step(m, d)
            self._support.contact_force(m, d, self._contact_ids, False, b["contact_force"][s])
            for name, source in sources.items():
                wp.copy(b[name][s], source)

    def step(self) -> SubstepRecord:
        """`substeps` physics steps of every world with `ctrl` held; raises FalldataError when a
        contact or constraint buffer overflowed (nothing is dropped silently)."""
        wp = self._wp
        cuda = wp.get_device(self.device).is_cuda
        if cuda:
            # torch wrote ctrl, states and fields on its own stream: let them land before Warp's
            # stream reads them, and let Warp's results land before torch reads the buffers.
            self._torch.cuda.current_stream(self.qpos.device).synchronize()
        with wp.ScopedDevice(self.device):
            if self.config.graph and cuda:
                if self._graph is None:
                    self._substeps()                         # compile outside the capture
                    with wp.ScopedCapture() as capture:
                        self._substeps()
                    self._graph = capture.graph
                else:
                    wp.capture_launch(self._graph)
            else:
                self._substeps()
            if cuda:
                wp.synchronize_device(self.device)
        self.check_overflow()
        return self.record

    def check_overflow(self) -> None:
        flags = self.d.overflow.numpy() & self._overflow_bits
        if flags.any():
            worlds = np.flatnonzero(flags)
            names = [n for n in _BUFFER_OVERFLOWS if hasattr(self._mjw.OverflowType, n)
                     and int(np.bitwise_or.reduce(flags)) & int(getattr(self._mjw.OverflowType, n))]
            raise FalldataError(f"MuJoCo Warp buffer overflow ({', '.join(names)}) in {len(worlds)} of "
                                f"{self.nworld} worlds: raise WarpConfig.nconmax_per_world (now "
                                f"{self.config.nconmax_per_world}) or njmax (now {self.config.njmax})")
        ncontact = int(self.d.nacon.numpy()[0])
        if ncontact > self.d.naconmax:
            raise FalldataError(f"MuJoCo Warp contact overflow: {ncontact} contacts, "
                                f"room for {self.d.naconmax}: raise WarpConfig.nconmax_per_world")
