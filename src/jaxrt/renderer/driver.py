"""``render(scene)`` and ``prepare_render(scene)``: a render planned (options checked, the accel
built, the schedule chosen, chunks planned), compiled once (:mod:`.stages`), then run chunk
after chunk (:mod:`.levels`), each chunk's results gathered while the next one is traced
(:mod:`.output`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from .. import devices
from ..accel import ACCELS, Accel, build
from ..camera import camera_basis
from ..errors import SceneError
from ..processes import ProcessError, gather
from ..scene import Scene
from ..shade import LightTable, MaterialTable, TransmissionTable
from ._state import PACKET, Frame, Sky, Surfaces, View, Zeros
from .chunks import local_chunk, merge_shares, pixel_rows, plan_chunks
from .levels import Chunks, render_chunk
from .memory import check_memory
from .options import RenderOptions
from .output import HostKind, Pixels, RenderResult, no_rays
from .schedule import COMPACT_FRACTION, Schedule, lanes, plan, summarize
from .stages import Setup, compile_programs


class PreparedRender:
    """A render ready to compile and run: made by :func:`prepare_render`.

    :meth:`compile` compiles the render's programs (or finds them compiled earlier in this
    process, or in the persistent cache) and returns the seconds it took; :meth:`run` renders
    (compiling first if needed). Each :meth:`run` renders the frame anew.

    Attributes:
        accel: the :class:`~jaxrt.accel.Accel` used. width, height: the image size.
        options: the checked :class:`RenderOptions`. schedule: how each pass is traced
            (:class:`~jaxrt.renderer.schedule.Schedule`). timings: ``build`` and, once
            compiled, ``compile`` seconds.
    """

    def __init__(self, scene: Scene, accel: Accel, build_seconds: float, options, schedule):
        self.accel, self.options, self.schedule = accel, options, schedule
        self.width, self.height = options.width, options.height
        self._num_lights = scene.num_lights
        self.timings = {"build": build_seconds}
        self._n_dev = devices.count()
        self._process, self._processes = jax.process_index(), jax.process_count()
        if jax.device_count() != self._n_dev * self._processes:
            raise ProcessError(
                f"the processes of a job must have as many devices each; this one has "
                f"{self._n_dev} of the job's {jax.device_count()} in {self._processes} processes"
            )
        self._plan = plan_chunks(
            self.width, self.height, options.chunk_tiles, self._n_dev, self._processes
        )
        self._host_chunks = [
            local_chunk(c, self._process, self._processes, self._n_dev) for c in self._plan
        ]
        # Host arrays go to the devices with device_put (jnp.asarray would compile a small
        # program for every new shape).
        self._chunks = [devices.split(c) for c in self._host_chunks]
        self._frame = devices.replicate(_frame(scene, accel, options))
        refracts = self._frame.transmission is not None
        self._through_glass = options.transmissive_shadows if refracts and options.shadows else 0
        self._programs = None
        # The run-time arguments of the programs: closest or any hit, and each light's index.
        self._flags = tuple(devices.replicate([np.bool_(False), np.bool_(True)]))
        self._light_ids = tuple(devices.replicate([np.int32(i) for i in range(scene.num_lights)]))
        self._setup = self._make_setup()

    def _make_setup(self) -> Setup:
        """The chunks' zeros, lanes and compact chunk, for compiling and running."""
        o, n_dev = self.options, self._n_dev
        packets = self._host_chunks[0].shape[0]
        per_device = packets * PACKET // n_dev
        capacity = packets // n_dev // COMPACT_FRACTION * PACKET
        ones = bool(self._through_glass)  # the light shadow rays carry through glass
        compact_zeros = None
        if self.schedule.compact and capacity:
            compact_zeros = Zeros.make(capacity // PACKET * n_dev, n_dev, o.stats, ones)
        return Setup(
            config=self.accel.config,
            depth=o.max_depth,
            shadows=o.shadows,
            through_glass=self._through_glass,
            stats=o.stats,
            num_lights=self._num_lights,
            n_dev=n_dev,
            frame=self._frame,
            chunk=self._chunks[0],
            flag=self._flags[0],
            light_id=self._light_ids[0] if self._light_ids else None,
            zeros=Zeros.make(packets, n_dev, o.stats, ones),
            compact_zeros=compact_zeros,
            capacity=capacity,
            lanes={w: lanes(w, per_device, o.slots) for w in (1, PACKET)},
            compact_lanes=lanes(1, capacity, o.slots),
        )

    def compile(self) -> float:
        """Compile the render's programs, or find them compiled in this process (then ~0 s).

        The programs are the traversal (one executable per packet width and ray layout,
        shared by every pass that uses it) and the small shading kernels; a persistent
        compile cache (:func:`jaxrt.compile_cache`) keeps them between processes.

        Returns:
            The seconds taken (also ``timings["compile"]``).
        """
        if self._programs is not None:
            return self.timings["compile"]
        from ..cache import ensure_default

        ensure_default()
        start = time.perf_counter()
        self._programs = compile_programs(self._setup, self.schedule)
        if self._processes > 1:  # the job's render starts when every process has compiled
            gather(np.zeros(1, np.int32))
        self.timings["compile"] = time.perf_counter() - start
        return self.timings["compile"]

    def run(self, output=None) -> RenderResult:
        """Render the frame: a :class:`RenderResult`.

        Arguments:
            output: None, or an ``.exr`` path to write the image to as it is rendered: a
                block of scanlines as soon as all its tiles are done, so that the whole frame
                is never held (``result.image`` is then None). The file appears, complete,
                when the render ends (written under a temporary name, then renamed; nothing
                is left on an error). Not with statistics (they are whole-frame arrays). In a
                multi-process job only process 0 writes.

        Raises:
            SceneError: ``output`` is not an ``.exr`` path, or given with statistics.
            ProcessError: another process of a multi-process job stopped.
        """
        if output is None:
            self._check_frame_memory()
            self.compile()
            return self._run(Pixels(self.width, self.height))
        path = Path(output)
        if path.suffix.lower() != ".exr":
            raise SceneError(
                f"run(output=) writes EXR scanlines: the file must end in .exr, got {str(path)!r}"
            )
        if self.options.stats:
            raise SceneError(
                "run(output=) never holds the whole frame, which the statistics need: render "
                "with stats=True without output=, then write_image()"
            )
        self.compile()
        if self._process != 0:  # process 0 writes what every process rendered
            return self._run(Pixels(self.width, self.height, discard=True))
        from ..io._atomic import write_atomically
        from ..io.image import ScanlineWriter

        done = []

        def write(tmp):
            with ScanlineWriter(tmp, self.width, self.height) as lines:
                done.append(self._run(Pixels(self.width, self.height, lines)))

        write_atomically(path, write)
        return done[0]

    def _check_frame_memory(self) -> None:
        """Refuse (SceneError) a whole frame that would not fit in memory (run() keeps one)."""
        o = self.options
        size = (self.width, self.height, o.max_depth, self._num_lights, o.chunk_tiles)
        check_memory(*size, stats=o.stats, refracts=self._frame.transmission is not None)

    def _chunks_context(self) -> Chunks:
        s = self._setup
        return Chunks(
            programs=self._programs,
            schedule=self.schedule,
            frame=self._frame,
            zeros=s.zeros,
            compact_zeros=s.compact_zeros,
            capacity=s.capacity,
            depth=s.depth,
            shadows=s.shadows,
            through_glass=s.through_glass,
            flags=self._flags,
            light_ids=self._light_ids,
        )

    def _run(self, pixels: Pixels) -> RenderResult:
        """Render every chunk, its colours into ``pixels``; the result (with ``pixels``'
        whole image, if it keeps one)."""
        counted, depth = self.options.stats, self.options.max_depth
        rows = sum(c.shape[0] for c in self._plan) if counted else 0
        # Statistics are kept in the chunks' own layout (rows of 64 lanes, chunk after chunk:
        # plain copies) and put in image order once at the end.
        kinds = lambda n: [HostKind.zeros((rows, PACKET), counted) for _ in range(n)]  # noqa: E731
        traced = kinds(1 + depth)
        lights = self._num_lights if self.options.shadows else 0
        shadow = kinds(lights)
        # Paths through glass: the refracted rays per level, and per level their hits' shadow
        # rays per light.
        levels = depth if self._frame.transmission is not None else 0
        refracted = _Refracted(kinds(levels), [kinds(lights) for _ in range(levels)])
        layout = []  # the tiles of each chunk, in the rows' order (every process's share)
        context = self._chunks_context()
        choices = []  # the scheduler's choices, per chunk
        hosts = (traced, shadow, refracted)
        start = time.perf_counter()
        with self._progress_bar() as bar:
            # Chunk c + 1 is queued before chunk c's results are waited for and copied out.
            pending, row = None, 0
            for c, chunk in enumerate(self._chunks):
                out, passes, chosen = render_chunk(context, chunk)
                choices.append(chosen)
                if pending is not None:
                    row = self._collect(pending, pixels, hosts, row, layout, bar)
                pending = (c, out, passes)
            self._collect(pending, pixels, hosts, row, layout, bar)
        image = pixels.finish()
        every = (*traced, *shadow, *refracted.traced, *sum(refracted.shadow, []))
        rays = int(sum(int(k.rays.sum()) for k in every))
        timings = dict(self.timings, execute=time.perf_counter() - start)
        timings["total"] = timings["build"] + timings["compile"] + timings["execute"]
        stats = self._stats(traced, shadow, refracted, layout) if counted else None
        schedule = summarize(self.schedule, choices)
        return RenderResult(image, timings, stats, self.accel.stats, rays, schedule)

    def _stats(self, traced, shadow, refracted: _Refracted, layout):
        """The :class:`~jaxrt.stats.RenderStats` of the host arrays, in image layout."""
        from ..stats import RenderStats

        width, height = self.width, self.height
        where = pixel_rows(layout, width, height)
        # Each light's shadow rays: at the hits of every kind of ray.
        lights = [[k, *(level[i] for level in refracted.shadow)] for i, k in enumerate(shadow)]
        per_light = tuple(HostKind.total(k, where) for k in lights)
        if not shadow:  # no shadow rays: every light's statistics are zero
            per_light = (no_rays(height, width),) * self._num_lights
        every = sum(lights, [])
        return RenderStats(
            primary=traced[0].kind(where),
            reflections=tuple(k.kind(where) for k in traced[1:]),
            shadow=HostKind.total(every, where) if every else no_rays(height, width),
            shadow_per_light=per_light,
            refractions=tuple(k.kind(where) for k in refracted.traced),
            refraction_shadow=tuple(
                HostKind.total(k, where) if k else no_rays(height, width) for k in refracted.shadow
            ),
        )

    def _collect(self, pending, pixels, hosts, row: int, layout: list, bar) -> int:
        """Wait for chunk ``c``'s passes (the progress bar advancing by the chunk's tiles as
        each pass finishes), gather every process's share of it, put its colours into
        ``pixels`` and its statistics into the host arrays from ``row`` on; the next row."""
        c, out, passes = pending
        tiles = int(np.count_nonzero(self._host_chunks[c][:, 0] >= 0))
        for packets in passes:
            if packets is not None:
                packets.block_until_ready()
            bar.update(tiles / len(passes))
        out = jax.device_get(out)
        if self._processes > 1:
            out = merge_shares(gather(out))
            chunk = np.concatenate(
                [
                    local_chunk(self._plan[c], q, self._processes, self._n_dev)
                    for q in range(self._processes)
                ]
            )
        else:
            chunk = self._host_chunks[c]
        color = np.asarray(out.color)
        pixels.add(chunk, color)
        layout.append(chunk)
        traced, shadow, refracted = hosts
        stored = [(traced, out.traced), (shadow, out.shadow), (refracted.traced, out.refracted)]
        stored += list(zip(refracted.shadow, out.refracted_shadow, strict=True))
        for hosts_, got_ in stored:
            for host, got in zip(hosts_, got_, strict=True):
                host.store(row, got)
        return row + color.shape[1]

    def _progress_bar(self):
        from tqdm import tqdm

        # This process's tiles (in a multi-process job only process 0 shows its bar), a
        # chunk's share for each of its tracing passes as the pass finishes.
        tiles = sum(int(np.count_nonzero(c[:, 0] >= 0)) for c in self._host_chunks)
        return tqdm(
            total=tiles,
            unit="tile",
            disable=not self.options.progress or self._process != 0,
            leave=False,
            desc=f"render {self.accel.kind} {self.width}x{self.height}",
            bar_format="{l_bar}{bar}| {n:.0f}/{total} tiles [{elapsed}<{remaining}]",
        )


class _Refracted(NamedTuple):
    """The host arrays of a render's refracted rays: per refraction level (none where no
    material transmits) the rays', and per level per light their hits' shadow rays'."""

    traced: list
    shadow: list


def _frame(scene: Scene, accel: Accel, options: RenderOptions) -> Frame:
    """What every chunk reads, on the host (replicated over the devices by the caller)."""
    width, height = options.width, options.height
    # The camera and the lights in the accel's frame, as its tree and primitives.
    camera = scene.camera._local(accel.origin, accel.scale)
    return Frame(
        accel.tree,
        accel.prims,
        View(
            np.asarray(camera_basis(camera, width, height)),
            np.asarray([width, height], np.int32),
        ),
        Surfaces(
            MaterialTable.from_materials(scene.materials), np.float32(scene.size() / accel.scale)
        ),
        LightTable.from_scene(scene, accel.origin, accel.scale),
        Sky(np.float32(options.ambient), scene.background.astype(np.float32)),
        TransmissionTable.from_materials(scene.materials),
    )


def _resolve_accel(scene: Scene, accel) -> Accel:
    """``accel`` if it is an :class:`Accel`, else the one its name builds for ``scene``."""
    if isinstance(accel, Accel):
        return accel
    if isinstance(accel, str):
        if accel not in ACCELS:
            raise SceneError(f"unknown accel {accel!r}; choose one of {', '.join(ACCELS)}")
        return build(scene, accel)
    raise SceneError(f"accel must be a name or an Accel, got {type(accel).__name__}")


def prepare_render(
    scene: Scene, options: RenderOptions | None = None, /, **changes
) -> PreparedRender:
    """Check the options, build the accel if named, choose the schedule and plan the render
    (nothing compiles yet).

    Arguments:
        scene: the :class:`~jaxrt.scene.Scene`.
        options: a :class:`RenderOptions` (default: every option at its default).
        **changes: options by name (``width=512, accel="bsp"``...), applied over ``options``:
            see :class:`RenderOptions` for each.

    Limits: an image side above :data:`jaxrt.errors.MAX_IMAGE_SIDE` (65536 pixels) is refused,
    and so is a render whose estimated host memory (the per-pixel ray statistics, which grow
    with ``max_depth``, and the chunk buffers; the whole image too when
    :meth:`PreparedRender.run` keeps it, checked there) exceeds the machine's physical memory
    (or a container's cgroup limit), before anything image-sized is allocated. Render smaller,
    with fewer reflection levels, or to an EXR file as it goes (``run(output=)``) to go on.

    Returns:
        A :class:`PreparedRender`: ``.compile()`` returns the compile seconds, ``.run()`` the
        :class:`RenderResult`.

    Raises:
        SceneError: an unknown option, a bad value, a side over the limit, or not enough
            memory.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
        >>> job = jaxrt.prepare_render(scene, width=16, height=16, progress=False)
        >>> seconds = job.compile()
        >>> job.run().image.shape
        (16, 16, 3)
    """
    o = RenderOptions.make(options, **changes).checked(scene)
    # What any render holds (a whole frame is checked by run(), unless written as it goes).
    size = (o.width, o.height, o.max_depth, scene.num_lights, o.chunk_tiles)
    refracts = bool((scene.materials.transmittance > 0).any())
    check_memory(*size, stats=o.stats, frame=False, refracts=refracts)
    acc = _resolve_accel(scene, o.accel)
    build_seconds = acc.stats.build_seconds if isinstance(o.accel, str) else 0.0
    schedule: Schedule = plan(o, scene)
    return PreparedRender(scene, acc, build_seconds, o, schedule)


def render(scene: Scene, options: RenderOptions | None = None, /, **changes) -> RenderResult:
    """Render a scene with Whitted ray tracing (``prepare_render(...).run()``).

    Arguments:
        scene: the :class:`~jaxrt.scene.Scene`.
        options: a :class:`RenderOptions` (default: every option at its default).
        **changes: options by name, applied over ``options`` (:class:`RenderOptions` says
            what each does): ``accel`` ("kd", "bsp", "bvh", "none" or an Accel), ``width``,
            ``height``, ``max_depth`` (3), ``shadows``, ``transmissive_shadows``, ``ambient``,
            ``chunk_tiles``, ``camera_packets``, ``reflection_packets``, ``shadow_packets``,
            ``compaction`` (None: the scheduler's choice), ``slots``, ``stats``, ``progress``.

    Returns:
        A :class:`RenderResult` with ``.image`` (H, W, 3) float32 linear RGB, ``.timings``,
        ``.stats``, ``.tree_stats``, ``.rays`` and ``.schedule``.

    Raises:
        SceneError: as :func:`prepare_render`.

    Example:
        >>> import jaxrt
        >>> scene = jaxrt.Scene.build(spheres=[[0, 0, 0, 1]], lights=[[5, 5, 5]])
        >>> jaxrt.render(scene, width=16, height=16).image.shape
        (16, 16, 3)
    """
    return prepare_render(scene, options, **changes).run()
