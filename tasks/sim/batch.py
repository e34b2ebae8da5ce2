"""Batched physics: many episodes stepped together as the worlds of one Newton model (mujoco_warp, one GPU).

One world runs faster on CPU MuJoCo than on a GPU; the GPU pays only when hundreds of worlds share each kernel launch.
Episodes keep their sequential code (``TaskEnv.reset`` -> expert -> success check): each runs in its own Python thread
against a :class:`WorldView`, which offers the interface of :class:`~mgwarp.tasks.sim.scene.Sim`. ``WorldView.step_frame``
is a barrier: once every still-running episode has asked for a frame, the coordinator (the thread that called
:meth:`BatchSim.run`) writes all joint targets, steps every world one frame, copies the state to the host once and
releases them. An episode that ends leaves the barrier; its world idles.

Results do not depend on thread scheduling: an episode reads only its world's slice of the host copy taken after the
step and writes only its own target array, and every Warp call (model building, robot binding, stepping) happens on
the coordinator thread while the episodes wait.

Worlds of one MuJoCo model must share their structure (body, joint, geom layout; only sizes, poses, masses, gains and
the like may differ per world). Episodes whose scenes differ in structure (:func:`structure_signature`) go into
separate models, each with its own solver, all stepped in the same frame.

    batch = BatchSim("cuda")
    results = batch.run([lambda make_sim: run_episode(job, make_sim) for job in jobs])  # make_sim -> TaskEnv(sim_factory=...)
"""

from __future__ import annotations

import contextlib
import hashlib
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import warp as wp

from .scene import FRAME_DT, SUBSTEPS, Sim

# Per-world contact and constraint capacities. mujoco_warp sizes its buffers once (its defaults, 48 contacts and 64
# constraint rows, are far below what the drawer and jar scenes reach on CPU MuJoCo: ~520 contacts within margin and
# ~180 rows). Overflow drops contacts silently, so it is checked every frame and raised.
NCONMAX = 768
NJMAX = 512


def check_device(device: str, name: str = "device") -> str:
    """The Warp device name for batched physics; a one-line ValueError (naming the argument ``name``) when it cannot run there."""
    device = str(device)
    if device.startswith("cuda"):
        if not wp.is_cuda_available():
            raise ValueError(
                f"{name}: batched worlds asked for {device!r}, but Warp sees no CUDA device here; "
                f"use {name} cpu (mujoco_warp on the CPU) or CPU processes (no batched worlds)"
            )
        if device != "cuda" and device not in [str(d) for d in wp.get_cuda_devices()]:
            raise ValueError(
                f"{name}: expected one of cuda, {', '.join(str(d) for d in wp.get_cuda_devices())} or cpu, got {device!r}"
            )
        return device
    if device == "cpu":
        return device
    raise ValueError(f"{name}: expected 'cuda', 'cuda:N' or 'cpu', got {device!r}")


def check_worlds(worlds, allow_zero: bool = True, name: str = "--batch-worlds") -> int:
    """The batch size as an int: K > 0 worlds per wave, or 0 (no batching) where ``allow_zero``; a ValueError naming ``name``."""
    ok = isinstance(worlds, (int, np.integer)) and not isinstance(worlds, bool) and worlds >= (0 if allow_zero else 1)
    if not ok:
        want = "0 (no batched worlds) or a positive number of worlds" if allow_zero else "a positive number of worlds"
        raise ValueError(f"{name}: expected {want}, got {worlds!r}")
    return int(worlds)


def structure_signature(builder) -> str:
    """Hash of what one MuJoCo model fixes for all its worlds: bodies, joints (types, axes counts, topology, which DOFs are
    limited or driven), geoms (body, type, collision flags and groups) and collision filters. Poses, sizes, masses,
    frictions and gains are per-world in mujoco_warp and are left out."""
    b = builder
    h = hashlib.sha256()

    def put(name, values):
        h.update(name.encode())
        h.update(np.asarray(values, np.int64).tobytes())

    put("bodies", [b.body_count])
    put("shape_body", b.shape_body)
    put("shape_type", [int(t) for t in b.shape_type])
    put("shape_flags", [int(f) for f in b.shape_flags])
    put("shape_group", b.shape_collision_group)
    put("joint_type", [int(t) for t in b.joint_type])
    put("joint_parent", b.joint_parent)
    put("joint_child", b.joint_child)
    put("joint_dof_dim", np.asarray(b.joint_dof_dim, np.int64).reshape(-1))
    put("joint_articulation", b.joint_articulation)
    put(
        "limited",
        [
            np.isfinite(lo) and np.isfinite(hi) and lo > -1e5 and hi < 1e5
            for lo, hi in zip(b.joint_limit_lower, b.joint_limit_upper)
        ],
    )
    put("target_mode", [int(m) for m in b.joint_target_mode])
    put("driven", [float(k) != 0.0 for k in b.joint_target_ke])
    put("filters", sorted((int(x), int(y)) for x, y in b.shape_collision_filter_pairs))
    for key in sorted(b.custom_attributes):
        vals = b.custom_attributes[key].values
        h.update(key.encode())
        if isinstance(vals, dict):
            put("rows", sorted(int(i) for i in vals))
        elif vals is not None:
            put("count", [len(vals)])
    return h.hexdigest()[:16]


class WorldView(Sim):
    """One world of a batch, with the interface of :class:`Sim` (readings, ``target``, ``step_frame``, ``world_boxes``).

    ``model``/``state`` are a single-world model of this episode's scene on the batch device: the robot binds against
    it (initial joint coordinates and targets) and the recorder renders from it afterwards; the physics runs in the
    batch's model. Readings are views into the host copy taken after the latest batched frame.
    """

    def __init__(self, batch: BatchSim, slot: int, scene, robot):  # noqa: D107 - Sim.__init__ is deliberately not called
        self.batch = batch
        self.slot = slot
        self.scene = scene
        self.robot = robot
        self.time = 0.0
        self.model = self.state = self.target = None
        self.frames_stepped = 0

    def _bind_local(self, device) -> None:
        """Build the single-world model and bind the robot to it (the coordinator runs this, in slot order)."""
        import newton

        self.model = self.scene.builder.finalize(device=device)
        self.state = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state)
        self._q_start = self.model.joint_q_start.numpy()
        self._qd_start = self.model.joint_qd_start.numpy()
        self.target = self.control.joint_target_q.numpy().copy()
        self.robot.bind(self)

    def _attach_world(self, group: _Group, world: int) -> None:
        self.group, self.world = group, world
        m = group.offsets
        self._body = slice(m["body"][world], m["body"][world + 1])
        self._coord = slice(m["coord"][world], m["coord"][world + 1])
        self._dof = slice(m["dof"][world], m["dof"][world + 1])

    # readings: this world's rows of the batch's latest host copy
    def joint_q(self) -> np.ndarray:
        return self.group.host["joint_q"][self._coord]

    def joint_qd(self) -> np.ndarray:
        return self.group.host["joint_qd"][self._dof]

    def body_q(self) -> np.ndarray:
        return self.group.host["body_q"][self._body]

    def body_qd(self) -> np.ndarray:
        return self.group.host["body_qd"][self._body]

    def step_frame(self) -> None:
        """Wait until every running episode of the batch asks for a frame; the coordinator steps them all together."""
        self.batch._frame_barrier(self)
        self.time += FRAME_DT
        self.frames_stepped += 1


@wp.kernel
def _ramp(prev: wp.array(dtype=wp.float32), target: wp.array(dtype=wp.float32), a: wp.float32, out: wp.array(dtype=wp.float32)):  # type: ignore[valid-type]
    # scene.ramp_target on the device: substep targets linear from the last frame's to this one's (a = (substep + 1) / SUBSTEPS)
    i = wp.tid()
    out[i] = prev[i] + a * (target[i] - prev[i])


@wp.kernel
def _or_flags(src: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.int32)):  # type: ignore[valid-type]
    i = wp.tid()
    dst[i] = dst[i] | src[i]


class _Group:
    """The worlds of one structure: one Newton model, one mujoco_warp solver, double-buffered state."""

    def __init__(self, views: list[WorldView], device, solver_options: dict, graph: bool):
        import newton
        from newton.solvers import SolverMuJoCo

        self.views = views
        main = newton.ModelBuilder()
        SolverMuJoCo.register_custom_attributes(main)
        for v in views:
            main.add_world(v.scene.builder)
        self.model = main.finalize(device=device)
        m = self.model
        self.offsets = {
            "body": m.body_world_start.numpy()[: m.world_count + 1],
            "coord": m.joint_coord_world_start.numpy()[: m.world_count + 1],
            "dof": m.joint_dof_world_start.numpy()[: m.world_count + 1],
        }
        self.state = m.state()
        self._next = m.state()
        self.control = m.control()
        newton.eval_fk(m, m.joint_q, m.joint_qd, self.state)
        # The solver is built before the robots' home pose is written, as Sim builds it before robot.bind.
        self.solver = SolverMuJoCo(m, use_mujoco_cpu=False, separate_worlds=True, **solver_options)
        # Hitting the iteration limits is not a capacity problem (CPU MuJoCo hits them silently too); don't print it.
        import mujoco_warp as mjw

        quiet = mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS
        self.solver.mjw_model.opt.warn_overflow = int(self.solver.mjw_model.opt.warn_overflow) & ~int(quiet)
        self._capacity_bits = int(mjw.OverflowType.ALL) & ~int(quiet)
        for w, v in enumerate(views):
            v._bind_local(device)
            v._attach_world(self, w)
            if v.target.shape[0] != v._coord.stop - v._coord.start:
                raise RuntimeError(
                    f"world {w}: its own model has {v.target.shape[0]} joint coordinates, the batch slice "
                    f"{v._coord.stop - v._coord.start}; the worlds' layout does not match add_world's"
                )
        q = np.concatenate([v.model.joint_q.numpy() for v in views])
        m.joint_q.assign(q)
        self.state.joint_q.assign(np.concatenate([v.state.joint_q.numpy() for v in views]))
        newton.eval_fk(m, self.state.joint_q, self.state.joint_qd, self.state)
        self.nconmax, self.njmax = solver_options["nconmax"], solver_options["njmax"]
        self._overflow = wp.zeros(self.solver.mjw_data.overflow.shape[0], dtype=wp.int32, device=m.device)
        self.graph = graph
        self._graph = None
        # Its own CUDA stream: the models' frames (hundreds of small kernels each, latency-bound at tens of worlds) run
        # side by side on the GPU instead of one after another on the default stream.
        self.stream = wp.Stream(m.device) if m.device.is_cuda else None
        self.running = len(views)
        # The ramp's end points (device arrays, so a captured frame replays with each frame's targets); start: as bound.
        bound = np.concatenate([v.target for v in views]).astype(np.float32)
        self._prev_target = wp.array(bound, dtype=wp.float32, device=m.device)
        self._target = wp.array(bound, dtype=wp.float32, device=m.device)
        self.refresh()

    def _on_stream(self):
        # sync_enter: the stream first waits for what the default stream has queued (the model's build, its first state)
        return wp.ScopedStream(self.stream) if self.stream is not None else contextlib.nullcontext()

    def refresh(self) -> None:
        s = self.state
        self.host = {
            "joint_q": s.joint_q.numpy().copy(),
            "joint_qd": s.joint_qd.numpy().copy(),
            "body_q": s.body_q.numpy().copy(),
            "body_qd": s.body_qd.numpy().copy(),
        }

    def _substeps(self) -> None:
        h = FRAME_DT / SUBSTEPS
        overflow = self.solver.mjw_data.overflow
        self._overflow.zero_()
        for i in range(SUBSTEPS):  # an even count: the frame ends in the buffer it started from (a graph can replay it)
            wp.launch(
                _ramp,
                dim=self._target.shape[0],
                inputs=[self._prev_target, self._target, (i + 1) / SUBSTEPS],
                outputs=[self.control.joint_target_q],
                device=self.model.device,
            )
            self.state.clear_forces()
            self.solver.step(self.state, self._next, self.control, None, h)
            self.state, self._next = self._next, self.state
            # Newton clears the flags before each substep: OR them up on the device (no host sync per substep).
            wp.launch(_or_flags, dim=overflow.shape[0], inputs=[overflow], outputs=[self._overflow], device=self.model.device)
        wp.copy(self._prev_target, self._target)

    def launch(self) -> None:
        """Queue one frame on this model's stream: the episodes' targets, then SUBSTEPS solver steps (with ``graph`` one
        launch, captured once)."""
        with self._on_stream():
            self._launch()

    def _launch(self) -> None:
        # This frame's targets; the substeps ramp to them from the last frame's (scene.ramp_target), as Sim.step_frame does.
        self._target.assign(np.concatenate([v.target for v in self.views]).astype(np.float32))
        if not self.graph:
            self._substeps()
            return
        if self._graph is None:
            # As Newton's examples do: capture before the first step (recording runs nothing), then replay every frame.
            # The substep count is even, so each replay starts and ends in the same state buffer.
            buffers = (self.state, self._next)
            try:
                with wp.ScopedCapture(device=self.model.device) as capture:
                    self._substeps()
            except Exception as e:  # noqa: BLE001 - e.g. a driver without conditional graph nodes: launch plainly instead
                self.state, self._next = buffers
                self.graph = False
                print(
                    f"BatchSim: graph capture failed on {self.model.device} ({type(e).__name__}: {e}); launching the "
                    "substeps' kernels one by one instead",
                    file=sys.stderr,
                )
                self._substeps()
                return
            if self.state is not buffers[0]:
                raise RuntimeError(f"SUBSTEPS={SUBSTEPS}: a replayed frame must end in its first state buffer (an even count)")
            self._graph = capture.graph
        wp.capture_launch(self._graph)

    def collect(self) -> None:
        """Wait for the frame, check the capacity flags, copy the state to the host."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)  # .numpy() copies on the null stream, which need not wait for ours
        flags = self._overflow.numpy() & self._capacity_bits
        if flags.any():
            w = int(np.flatnonzero(flags)[0])
            raise RuntimeError(
                f"mujoco_warp buffer overflow (OverflowType flags {int(flags[w]):#x}) in world {w} of a "
                f"{len(self.views)}-world model: raise BatchSim's nconmax (now {self.nconmax}) or njmax (now {self.njmax})"
            )
        self.refresh()


class BatchSim:
    """Runs episode functions in threads, their physics batched as worlds of Newton models on ``device``.

    ``run(fns)``: each ``fn(make_sim)`` runs one episode, passing ``make_sim`` as the ``sim_factory`` of its TaskEnv (it is
    called once, from ``TaskEnv.reset``); ``run`` returns the functions' results in order and re-raises the first
    exception an episode raised once all have ended.
    """

    def __init__(
        self,
        device: str = "cuda",
        nconmax: int = NCONMAX,
        njmax: int = NJMAX,
        graph: bool = True,
        cone: str = "elliptic",
        impratio: float = 10.0,
        iterations: int = 50,
        ls_iterations: int = 20,
    ):
        self.device = check_device(device)
        # graph: capture each model's frame (SUBSTEPS solver steps, hundreds of kernel launches each) once and replay it:
        # a CUDA graph on CUDA, Warp's recorded launches on the CPU (17x faster there than launching from Python, with
        # bit-identical results: tests/test_batch.py checks it).
        self.graph = bool(graph)
        for name, val in (("nconmax", nconmax), ("njmax", njmax)):
            if not isinstance(val, (int, np.integer)) or val < 1:
                raise ValueError(f"{name}: expected a positive integer, got {val!r}")
        # The CPU Sim's solver settings, so the batched physics is the same model up to the engine.
        self.solver_options = dict(
            nconmax=int(nconmax),
            njmax=int(njmax),
            cone=cone,
            impratio=impratio,
            iterations=iterations,
            ls_iterations=ls_iterations,
        )
        # One lock, two conditions: episodes wake the coordinator only when the last of them arrives, and the coordinator
        # wakes them once per frame (one shared condition would wake every waiting episode at every arrival).
        self._lock = threading.Lock()
        self._to_coordinator = threading.Condition(self._lock)
        self._to_episodes = threading.Condition(self._lock)
        self.groups: list[_Group] = []
        self.timing = {"build": 0.0, "step": 0.0, "frames": 0}

    # ------------------------------------------------------------------------------------------ episode side
    def factory(self, slot: int) -> Callable:
        def make_sim(scene, robot) -> WorldView:
            return self._attach(slot, scene, robot)

        return make_sim

    def _attach(self, slot: int, scene, robot) -> WorldView:
        with self._lock:
            if self._views[slot] is not None:
                raise RuntimeError(f"episode {slot}: the batch's sim factory was called twice (one reset per episode and batch)")
            view = WorldView(self, slot, scene, robot)
            self._views[slot] = view
            self._unattached -= 1
            self._running += 1
            self._to_coordinator.notify()
            while not self._built and self._error is None:
                self._to_episodes.wait()
            self._raise_if_aborted()
        return view

    def _frame_barrier(self, view: WorldView) -> None:
        with self._lock:
            self._raise_if_aborted()
            gen = self._generation
            self._waiting += 1
            if self._waiting == self._running:
                self._to_coordinator.notify()
            while self._generation == gen and self._error is None:
                self._to_episodes.wait()
            self._raise_if_aborted()

    def _raise_if_aborted(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"batch aborted: {self._error!r}")

    def _worker(self, slot: int, fn: Callable) -> None:
        try:
            self._results[slot] = fn(self.factory(slot))
        except BaseException as e:  # noqa: BLE001 - handed to the coordinator, re-raised from run()
            self._errors[slot] = e
        finally:
            with self._lock:
                view = self._views[slot]
                if view is None:
                    self._unattached -= 1
                    self._views[slot] = False  # ended without a world (a later factory call is refused)
                else:
                    self._running -= 1
                    group = getattr(view, "group", None)
                    if group is not None:
                        group.running -= 1
                self._to_coordinator.notify()

    # ------------------------------------------------------------------------------------------ coordinator
    def run(self, fns: list[Callable]) -> list:
        n = len(fns)
        if n == 0:
            return []
        self._views: list = [None] * n
        self._results = [None] * n
        self._errors: list[BaseException | None] = [None] * n
        self._unattached, self._running, self._waiting, self._generation = n, 0, 0, 0
        self._built = False
        self._error = None
        self.groups = []
        threads = [
            threading.Thread(target=self._worker, args=(i, fn), name=f"episode-{i}", daemon=True) for i, fn in enumerate(fns)
        ]
        for t in threads:
            t.start()
        try:
            with self._lock:
                while self._unattached > 0:
                    self._to_coordinator.wait()
                t0 = time.perf_counter()
                self._build([v for v in self._views if v])
                self.timing["build"] += time.perf_counter() - t0
                self._built = True
                self._to_episodes.notify_all()
                self._coordinate()
        except BaseException as e:
            with self._lock:
                self._error = e
                self._to_episodes.notify_all()
            for t in threads:
                t.join()
            raise
        for t in threads:
            t.join()
        for err in self._errors:
            if err is not None:
                raise err
        return list(self._results)

    def _build(self, views: list[WorldView]) -> None:
        by_sig: dict[str, list[WorldView]] = {}
        for v in views:  # slot order: the world layout does not depend on which thread attached first
            by_sig.setdefault(structure_signature(v.scene.builder), []).append(v)
        for vs in by_sig.values():
            # Its episodes wait in _attach until the build is done, so all of them are still running.
            self.groups.append(_Group(vs, self.device, self.solver_options, self.graph))

    def _coordinate(self) -> None:
        """(Holding the lock.) Step whenever every running episode waits for a frame, until all have ended."""
        while True:
            while self._running > 0 and self._waiting < self._running:
                self._to_coordinator.wait()
            if self._running == 0:
                return
            t0 = time.perf_counter()
            live = [g for g in self.groups if g.running > 0]  # a model whose episodes have all ended is not stepped any more
            for g in live:  # queue every model's frame before waiting on any (CUDA runs them while Python queues the next)
                g.launch()
            for g in live:
                g.collect()
            self.timing["step"] += time.perf_counter() - t0
            self.timing["frames"] += 1
            self._waiting = 0
            self._generation += 1
            self._to_episodes.notify_all()
