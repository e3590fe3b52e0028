"""The 3D view of the instrument (viser): tube, tip, workspace, planned and measured paths, laser target and marks.

The console's 2D views show the mosaic; this one shows where the instrument is: the steel tube bent by the cams,
its tip sweeping the scan, the path it was asked to follow and the one it really took, and where the laser is aimed
and has fired. It is display only. viser has no authentication and any browser that reaches it may connect, so the
scene's one GUI control ("Frame tip and scan") moves only the camera of the browser that pressed it, and nothing
in this module calls an engine command; it reads the engine's telemetry topic and event log and nothing else.

Look (server.scene3d_style): the console's dark theme, a legend of every colour, no developer controls or server
address. Camera: framed on the tip (with the linear workspace in view) at start, and on the tip and the scan's plan
whenever a scan's plan is shown; every connected browser is moved, and a new one or a reload starts there. The last
2.4 mm of the tube's wall is drawn as an outline (TUBE_CUTAWAY_SEGMENTS): the scan lies inside the tube's
footprint, and the wall would grey every view of it from the clamp's side.

Scene frame (mm, right-handed): x and y are the drive frame (x right, y down seen from the clamp, um / 1000); the
origin is where the tip sits at 0 V (the centre of the linear workspace); z runs along the tube's unloaded axis from
the clamp towards the tissue. The clamp is at z = -(length - shortening at the centre), on the unloaded axis at
drive (+reach, -reach). Every path (plan, measured trail, workspace squares, target, marks) is drawn on the surface
the tip sweeps, z = shortening(centre) - shortening(tip), from engine.kinematics, so the paths lie where the tip
really goes (the tip moves back by up to 0.2 mm towards the clamp at the far corner). The tip's distance from the
tissue contact plane (the axial deviation, < 50 um over the linear workspace) is too small to see at this scale and
is shown as a number on the tip's label.

The tube is drawn along the point-load cantilever's elastic curve (cam at distance a from the clamp): lateral
deflection w(x) / delta = x^2 (3a - x) / (a^2 (3 S_l - a)) up to the cam and (3x - a) / (3 S_l - a) beyond, times
the tip's deflection from the unloaded axis; the axial shortening is spread linearly along the tube (exact at both
ends, a few um off in between). The outer and inner diameters come from config.tube.

Updates: viser sends every property change to every browser, so the scene is updated in batches at a modest rate
(rate_hz, 10 Hz by default) from its own thread: each batch drains a bounded telemetry subscription (the engine's
publish never waits for it; a slow batch drops the oldest samples, which only thins the trail) and polls the event
log for laser pulses. The measured trail is kept in chunks; only the newest chunk is re-sent, so a long scan costs
the same bandwidth per update as a short one.

Binding: loopback by default, like the console server; any other address is refused unless the caller says
authentication is configured for the deployment (the view itself still has none: it is read-only by construction).
viser's own "share" tunnel, which any connected browser could ask for, is switched off (_refuse_share_requests).

Over 400 lines because the scene is one viser document: geometry, the handles fed from telemetry and events, and the
bind check share the scene's handles and its update thread.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
from numpy.typing import ArrayLike
from viser import _messages as viser_messages

from engine.config import InstrumentConfig
from engine.events import EventCode
from engine.kinematics import Kinematics
from engine.publish import Subscription, SubscriptionClosed
from engine.telemetry import Telemetry
from engine.trajectory import build_trajectory
from server.scene3d_style import (
    ACCENT,
    FRAME_BUTTON_LABEL,
    LINEAR_WORKSPACE,
    MARK,
    PLAN,
    REACHABLE_WORKSPACE,
    STEEL,
    TARGET,
    TIP,
    TRAIL,
    CameraPose,
    bounding_frame,
    frame_camera,
    legend_html,
    narrowest_fov,
    solid_background,
)
from server.settings import is_loopback

if TYPE_CHECKING:
    from engine.engine import Engine

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 10.0
TELEMETRY_BUFFER = 256
"""Telemetry samples buffered between two batches: 4 s at the engine's 60 Hz, far more than one 10 Hz batch."""

TRAIL_CHUNK_POINTS = 600
"""Measured points per trail chunk (10 s at 60 Hz telemetry); only the newest chunk is re-sent on each update."""

TRAIL_MAX_CHUNKS = 60
"""Chunks kept (10 minutes of scanning); beyond that the oldest chunk is removed from the scene."""

TRAIL_NODE_OFFSET_MM = (0.0, 0.0, -0.01)
"""The trail's nodes sit 10 um towards the clamp (their points stay exact): where the measured path runs on the
planned one, both lie on the same surface and the plan would hide it from a view from the clamp's side (a few um
are below the depth buffer's resolution at viewing distance)."""

PLAN_MAX_POINTS = 4000
"""The planned path is decimated to at most this many points (a 1 kHz plan has far more than a browser needs)."""

VIEW_FOV_RAD = math.radians(20.0)
"""The camera's vertical field of view: narrow, so that the camera frames a 0.6 mm scan from outside the tube
(which is 3.3 mm wide around the tip) instead of from inside its bore."""
TIP_OPACITY = 0.7
"""The tip's field of view is drawn over the paths it sweeps; see-through, so the newest trail shows under it."""

TUBE_RINGS = 25
TUBE_OPACITY = 0.25
"""The tube is as wide as the workspace and seen from the clamp's side it would hide the paths: it is see-through."""
TUBE_SIDES = 16
TUBE_CUTAWAY_SEGMENTS = 1
"""Segments of the wall left out at the tip end (one, 2.4 mm of the 58 mm tube), drawn as an outline instead: the
scan lies inside the tube's 3.3 mm footprint, so from the clamp's side every view of it would pass through the wall
and be greyed by it. The outline (the rim and four lines along the wall) still shows where the tube ends."""
TUBE_OUTLINE_SIDES = (0, TUBE_SIDES // 4, TUBE_SIDES // 2, 3 * TUBE_SIDES // 4)
WORKSPACE_EDGE_POINTS = 40
# Lines are sized in screen pixels: the paths are a few um apart on a 58 mm instrument, so world-sized lines would
# be sub-pixel at one zoom and blobs at another. The trail is the widest, so it shows where it runs on the plan.
TARGET_CIRCLE_POINTS = 48

RECORDED_STATES = frozenset({"scanning"})
"""Instrument states in which measured tip positions are added to the trail (approach and scan)."""


class BindRefused(ValueError):
    """The 3D view was asked to listen on a non-loopback address without authentication configured."""


def check_bind_host(host: str, auth_configured: bool) -> None:
    """Refuse a non-loopback host unless authentication is configured: the view would be open to the network."""
    if not host:
        raise BindRefused("the 3D view needs a host to bind to, got an empty string")
    if not auth_configured and not is_loopback(host):
        raise BindRefused(
            f"refusing to bind the 3D view to {host!r}: without authentication configured only "
            "loopback addresses (127.0.0.1, ::1, localhost) are allowed"
        )


def _finite_pair(value: Any) -> tuple[float, float] | None:
    """(x, y) from a telemetry pair, or None when it is missing or not two finite numbers."""
    if value is None:
        return None
    try:
        x, y = float(value[0]), float(value[1])
    except (TypeError, ValueError, IndexError):
        return None
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


def _triple(values: ArrayLike) -> tuple[float, float, float]:
    x, y, z = np.asarray(values, dtype=float).reshape(3)
    return float(x), float(y), float(z)


def _segments(polyline_mm: np.ndarray) -> np.ndarray:
    """(N, 3) polyline -> (N - 1, 2, 3) line segments, as viser draws them."""
    points = np.asarray(polyline_mm, dtype=np.float32).reshape(-1, 3)
    if len(points) < 2:
        return np.zeros((0, 2, 3), dtype=np.float32)
    return np.stack([points[:-1], points[1:]], axis=1)


def _square_outline_um(half_x_um: float, half_y_um: float) -> np.ndarray:
    """Closed outline of the square |x| <= half_x, |y| <= half_y, sampled along each edge (it is drawn curved)."""
    s = np.linspace(-1.0, 1.0, WORKSPACE_EDGE_POINTS, endpoint=False)
    ones = np.ones_like(s)
    edges = [np.stack([s, -ones], 1), np.stack([ones, s], 1), np.stack([-s, ones], 1), np.stack([-ones, -s], 1)]
    outline = np.concatenate([*edges, [[-1.0, -1.0]]])
    return outline * np.array([half_x_um, half_y_um])


def _refuse_share_requests(server: viser.ViserServer) -> None:
    """Drop viser's handler for a browser's "share" request.

    viser lets any connected browser ask the server for a public share URL, a tunnel through viser's relay that
    would put the view on the internet past the loopback binding. Hiding the button is not enough (a client can send
    the message anyway), so the handler goes; viser offers no public switch for it, hence the private names.
    """
    server._websock_server.unregister_handler(viser_messages.ShareUrlRequest)


class TipScene:
    """The viser scene of one instrument; see the module docstring for the frame and the update policy.

    Use: scene = TipScene(config); scene.start(); scene.attach(engine) ... scene.stop(). Without attach, feed it
    with update_from(telemetry samples), set_plan, set_target and add_ablation_mark. An attached scene follows the
    engine: its plan, target and marks come from the current scan, the laser interlock and the event log.
    """

    def __init__(
        self,
        config: InstrumentConfig,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        auth_configured: bool = False,
        rate_hz: float = DEFAULT_RATE_HZ,
        trail_chunk_points: int = TRAIL_CHUNK_POINTS,
        trail_max_chunks: int = TRAIL_MAX_CHUNKS,
    ) -> None:
        check_bind_host(host, auth_configured)
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535 (0: any free port), got {port}")
        if not (math.isfinite(rate_hz) and 0.1 <= rate_hz <= 60.0):
            raise ValueError(f"rate_hz must be between 0.1 and 60 Hz, got {rate_hz}")
        if trail_chunk_points < 2 or trail_max_chunks < 1:
            raise ValueError(
                f"the trail needs chunks of at least 2 points and at least 1 chunk, got "
                f"trail_chunk_points={trail_chunk_points}, trail_max_chunks={trail_max_chunks}"
            )
        self.config = config
        self.host = host.strip("[]")
        self.port = port
        self.rate_hz = rate_hz
        self._trail_chunk_points = trail_chunk_points
        self._trail_max_chunks = trail_max_chunks
        self._kinematics = Kinematics(config)
        self._lock = threading.RLock()
        self._server: viser.ViserServer | None = None

        tube = config.tube
        reach_um = config.workspace.reachable_half_width_um
        self._unloaded_xy_um = np.array([reach_um, -reach_um])
        self._centre_shortening_um = float(self._kinematics.tip_axial_shortening_um(np.zeros(2)))
        self._clamp_z_mm = -(tube.length_mm - self._centre_shortening_um / 1000.0)
        x_mm = np.linspace(0.0, tube.length_mm, TUBE_RINGS)
        a, s_l = tube.cam_distance_mm, tube.length_mm
        self._ring_fraction = x_mm / s_l
        self._elastic_shape = np.where(
            x_mm <= a, x_mm**2 * (3 * a - x_mm) / (a**2 * (3 * s_l - a)), (3 * x_mm - a) / (3 * s_l - a)
        )
        angles = np.linspace(0.0, 2.0 * math.pi, TUBE_SIDES, endpoint=False)
        circle = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        self._outer_ring_mm = circle * tube.outer_diameter_mm / 2.0
        self._inner_ring_mm = circle * tube.inner_diameter_mm / 2.0
        self._tube_faces = self._build_tube_faces()

        self._tip_um = np.zeros(2)
        self._state: str | None = None
        self._scan_id: int | None = None
        self._plan_xy_um: np.ndarray | None = None
        self._target_um: tuple[float, float] | None = None
        self._marks_um: list[tuple[float, float]] = []
        self._trail_chunks: list[np.ndarray] = []
        self._live_chunk: list[tuple[float, float, float]] = []
        self._trail_handles: list[Any] = []
        self._trail_chunk_count = 0

        self._engine: Engine | None = None
        self._telemetry: Subscription[Telemetry] | None = None
        self._last_event_seq: int | None = None
        self._telemetry_dropped = 0
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()

        self.tube: Any = None
        self.tube_outline: Any = None
        self.tip: Any = None
        self.tip_label: Any = None
        self.linear_workspace: Any = None
        self.reachable_workspace: Any = None
        self.plan: Any = None
        self.target: Any = None
        self.marks: Any = None

    # ------------------------------------------------------------------------------------------------- geometry

    def surface_points_mm(self, xy_um: ArrayLike) -> np.ndarray:
        """Drive-frame tip positions (..., 2) um -> scene points (..., 3) mm on the surface the tip sweeps."""
        xy = np.asarray(xy_um, dtype=float)
        if xy.ndim == 0 or xy.shape[-1] != 2:
            raise ValueError(f"positions must have shape (..., 2) in um, got shape {xy.shape}")
        z_mm = (self._centre_shortening_um - self._kinematics.tip_axial_shortening_um(xy)) / 1000.0
        return np.concatenate([xy / 1000.0, z_mm[..., None]], axis=-1)

    def _tube_centreline_mm(self, tip_um: np.ndarray) -> np.ndarray:
        """(TUBE_RINGS, 3) centreline of the tube bent so that its tip is at tip_um."""
        lateral_um = self._unloaded_xy_um + np.outer(self._elastic_shape, tip_um - self._unloaded_xy_um)
        tip_z_mm = float(self.surface_points_mm(tip_um)[2])
        z_mm = self._clamp_z_mm + self._ring_fraction * (tip_z_mm - self._clamp_z_mm)
        return np.concatenate([lateral_um / 1000.0, z_mm[:, None]], axis=1)

    def _tube_vertices_mm(self, tip_um: np.ndarray) -> np.ndarray:
        centre = self._tube_centreline_mm(tip_um)[:, None, :]
        outer = (centre + self._outer_ring_mm[None]).reshape(-1, 3)
        inner = (centre + self._inner_ring_mm[None]).reshape(-1, 3)
        return np.concatenate([outer, inner]).astype(np.float32)

    def _build_tube_faces(self) -> np.ndarray:
        """Triangles of the outer wall, the inner wall and the annular ends (the mesh is drawn double-sided), up to
        the cutaway: the rings beyond it keep their vertices (the tube's geometry reaches the tip) but no faces."""
        ring = np.arange(TUBE_SIDES)
        nxt = (ring + 1) % TUBE_SIDES
        inner_offset = TUBE_RINGS * TUBE_SIDES
        last_ring = TUBE_RINGS - 1 - TUBE_CUTAWAY_SEGMENTS
        faces = []
        for base in (0, inner_offset):
            for i in range(last_ring):
                a, b = base + i * TUBE_SIDES + ring, base + i * TUBE_SIDES + nxt
                c, d = a + TUBE_SIDES, b + TUBE_SIDES
                faces += [np.stack([a, b, d], 1), np.stack([a, d, c], 1)]
        for i in (0, last_ring):
            outer_a, outer_b = i * TUBE_SIDES + ring, i * TUBE_SIDES + nxt
            inner_a, inner_b = outer_a + inner_offset, outer_b + inner_offset
            faces += [np.stack([outer_a, outer_b, inner_b], 1), np.stack([outer_a, inner_b, inner_a], 1)]
        return np.concatenate(faces).astype(np.uint32)

    @staticmethod
    def _tube_outline_segments(vertices_mm: np.ndarray) -> np.ndarray:
        """The cut-away end of the tube as lines: the outer rim at the tip and four lines along the outer wall."""
        outer = vertices_mm[: TUBE_RINGS * TUBE_SIDES].reshape(TUBE_RINGS, TUBE_SIDES, 3)
        rim = _segments(np.concatenate([outer[-1], outer[-1][:1]]))
        cut = TUBE_RINGS - 1 - TUBE_CUTAWAY_SEGMENTS
        along = [_segments(outer[cut:, side]) for side in TUBE_OUTLINE_SIDES]
        return np.concatenate([rim, *along]).astype(np.float32)

    # ------------------------------------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str:
        """Where a browser opens the view (after start(); the bound port, also when port 0 asked for any)."""
        if self._server is None:
            raise RuntimeError("the 3D view is not started")
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self._server.get_port()}"

    @property
    def running(self) -> bool:
        return self._server is not None

    @property
    def telemetry_dropped(self) -> int:
        """Telemetry samples the engine published that no batch took in time (each one a gap in the trail)."""
        return self._telemetry_dropped

    def start(self) -> None:
        """Start the viser server and build the scene; idempotent."""
        with self._lock:
            if self._server is not None:
                return
            server = viser.ViserServer(host=self.host, port=self.port, label="endoscan 3D view", verbose=False)
            self._server = server
            try:
                self._build_scene(server)
            except Exception:
                self._server = None
                server.stop()
                raise
            logger.info("3D view at %s", self.url)
        if self._engine is not None:
            self._start_thread()

    def stop(self) -> None:
        """Stop the update thread, detach from the engine (releasing its telemetry subscription), stop viser."""
        self._stopping.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        with self._lock:
            if self._telemetry is not None:
                self._telemetry.close()
            self._engine, self._telemetry = None, None
            server, self._server = self._server, None
            self._trail_handles = []
            self.tube = self.tube_outline = self.tip = self.tip_label = self.linear_workspace = (
                self.reachable_workspace
            ) = None
            self.plan = self.target = self.marks = None
        if server is not None:
            server.stop()

    def __enter__(self) -> TipScene:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def attach(self, engine: Engine) -> None:
        """Follow an engine: subscribe to its telemetry and poll its event log in batches at rate_hz."""
        with self._lock:
            if self._engine is not None:
                raise RuntimeError("the 3D view is already attached to an engine")
            self._engine = engine
            self._telemetry = engine.telemetry.subscribe(TELEMETRY_BUFFER)
        if self._server is not None:
            self._start_thread()

    def _start_thread(self) -> None:
        if self._thread is not None:
            return
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name="scene3d-updates", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        while not self._stopping.wait(period_s):
            try:
                self.pump()
            except SubscriptionClosed:
                return
            except Exception:
                logger.exception("3D view update failed; the next batch retries")

    # ---------------------------------------------------------------------------------------------- scene build

    def _build_scene(self, server: viser.ViserServer) -> None:
        """Pre-send every node once; updates then change points and positions only."""
        _refuse_share_requests(server)
        scene = server.scene
        scene.set_up_direction("-z")
        server.initial_camera.up = (0.0, 0.0, -1.0)
        self._frame_everyone(server)
        self._build_panel(server)
        ws = self.config.workspace
        reach = ws.reachable_half_width_um
        self.reachable_workspace = scene.add_line_segments(
            "/workspace/reachable",
            _segments(self.surface_points_mm(_square_outline_um(reach, reach))),
            REACHABLE_WORKSPACE,
            thickness=2.0,
            thickness_units="screen",
        )
        self.linear_workspace = scene.add_line_segments(
            "/workspace/linear",
            _segments(self.surface_points_mm(_square_outline_um(ws.half_width_x_um, ws.half_width_y_um))),
            LINEAR_WORKSPACE,
            thickness=3.0,
            thickness_units="screen",
        )
        vertices = self._tube_vertices_mm(self._tip_um)
        self.tube = scene.add_mesh_simple(
            "/instrument/tube", vertices, self._tube_faces, color=STEEL, side="double", opacity=TUBE_OPACITY
        )
        self.tube_outline = scene.add_line_segments(
            "/instrument/tube_outline",
            self._tube_outline_segments(vertices),
            STEEL,
            thickness=1.5,
            thickness_units="screen",
        )
        # The tip is drawn as the probe's field of view: the patch of tissue imaged at this moment.
        fov_radius_mm = self.config.active_probe.fov_um / 2000.0
        self.tip = scene.add_icosphere(
            "/instrument/tip",
            radius=fov_radius_mm,
            color=TIP,
            opacity=TIP_OPACITY,
            position=tuple(self.surface_points_mm(self._tip_um)),
        )
        self.tip_label = scene.add_label(
            "/instrument/tip_label", self._label_text(), position=tuple(self.surface_points_mm(self._tip_um))
        )
        self.plan = scene.add_line_segments(
            "/scan/plan", self._plan_segments(), PLAN, thickness=2.0, thickness_units="screen"
        )
        self._trail_handles = []
        for index, chunk in enumerate(self._trail_chunks):
            self._trail_handles.append(self._add_trail_handle(scene, index, chunk))
        self._trail_handles.append(self._add_trail_handle(scene, self._trail_chunk_count, self._live_points()))
        laser = self.config.laser
        angles = np.linspace(0.0, 2.0 * math.pi, TARGET_CIRCLE_POINTS + 1)
        circle_mm = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], 1) * laser.spot_diameter_um / 2e3
        self.target = scene.add_line_segments(
            "/laser/target",
            _segments(circle_mm),
            TARGET,
            thickness=2.5,
            thickness_units="screen",
            position=self._target_position(),
            visible=self._target_um is not None,
        )
        self.marks = scene.add_point_cloud(
            "/laser/marks",
            self._marks_points(),
            MARK,
            point_size=laser.spot_diameter_um / 1000.0,
            point_shape="circle",
            precision="float32",
        )

    def _build_panel(self, server: viser.ViserServer) -> None:
        """The console's dark theme, the legend and the one view control: no share button, no logo, no developer
        controls (see server.scene3d_style), and the background painted the console's colour."""
        server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False, brand_color=ACCENT)
        server.scene.set_background_image(solid_background(), format="png")
        server.gui.add_html(legend_html())
        frame_button = server.gui.add_button(FRAME_BUTTON_LABEL, icon=viser.Icon.FOCUS_CENTERED)

        @frame_button.on_click
        def _(event: viser.GuiEvent[viser.GuiButtonHandle]) -> None:
            # Only the camera of the browser that pressed it moves: the view stays display only.
            if event.client is not None:
                self._frame_client(event.client)

        # A browser that opens the view (or reloads it) starts on the tip where it is now, not where it was when
        # the initial camera was last set.
        server.on_client_connect(self._frame_client)

    def _add_trail_handle(self, scene: viser.SceneApi, index: int, points_mm: np.ndarray) -> Any:
        return scene.add_line_segments(
            f"/scan/measured/{index:05d}",
            _segments(points_mm),
            TRAIL,
            thickness=3.5,
            thickness_units="screen",
            position=TRAIL_NODE_OFFSET_MM,
        )

    # ------------------------------------------------------------------------------------------------ read-outs

    @property
    def trail(self) -> Any:
        """The handle of the newest measured-trail chunk, the one that grows (None before start())."""
        return self._trail_handles[-1] if self._trail_handles else None

    @property
    def trail_handles(self) -> tuple[Any, ...]:
        return tuple(self._trail_handles)

    def trail_points_mm(self) -> np.ndarray:
        """Every measured point kept, oldest first, (N, 3) mm in the scene frame (each once: a chunk's first point
        repeats the previous chunk's last, so that the drawn line has no gap)."""
        with self._lock:
            chunks = [*self._trail_chunks, self._live_points()]
            return np.concatenate([chunks[0], *(chunk[1:] for chunk in chunks[1:])]).reshape(-1, 3)

    @property
    def tip_um(self) -> tuple[float, float]:
        return float(self._tip_um[0]), float(self._tip_um[1])

    @property
    def marks_um(self) -> tuple[tuple[float, float], ...]:
        return tuple(self._marks_um)

    def _live_points(self) -> np.ndarray:
        return np.asarray(self._live_chunk, dtype=np.float32).reshape(-1, 3)

    def _plan_segments(self) -> np.ndarray:
        if self._plan_xy_um is None:
            return np.zeros((0, 2, 3), dtype=np.float32)
        return _segments(self.surface_points_mm(self._plan_xy_um))

    def _target_position(self) -> tuple[float, float, float]:
        if self._target_um is None:
            return (0.0, 0.0, 0.0)
        x, y, z = self.surface_points_mm(np.array(self._target_um))
        return (float(x), float(y), float(z))

    def _marks_points(self) -> np.ndarray:
        if not self._marks_um:
            return np.zeros((0, 3), dtype=np.float32)
        return self.surface_points_mm(np.array(self._marks_um)).astype(np.float32)

    def _label_text(self) -> str:
        deviation_um = float(self._kinematics.tip_axial_deviation_um(self._tip_um))
        state = f"{self._state}  " if self._state else ""
        return (
            f"{state}tip x {self._tip_um[0]:.0f} µm, y {self._tip_um[1]:.0f} µm, axial deviation {deviation_um:+.1f} µm"
        )

    # --------------------------------------------------------------------------------------------------- camera

    def _framing(self, aspect: float = 1.0) -> CameraPose:
        """Where the camera goes: on the tip and the current scan's plan together, or, before any scan, on the tip
        with the linear workspace around it in view; fitted to a canvas of this aspect (width / height)."""
        tip_mm = self.surface_points_mm(self._tip_um)
        if self._plan_xy_um is None:
            ws = self.config.workspace
            reach_mm = max(ws.half_width_x_um, ws.half_width_y_um) / 1000.0
            centre, half = tip_mm, reach_mm + float(np.max(np.abs(tip_mm[:2])))
        else:
            centre, half = bounding_frame(np.vstack([self.surface_points_mm(self._plan_xy_um), tip_mm]))
        return frame_camera(centre, half, narrowest_fov(VIEW_FOV_RAD, aspect))

    def _frame_everyone(self, server: viser.ViserServer) -> None:
        """Frame every browser: the initial camera (new browsers, a reload) and each connected browser's own."""
        pose = self._framing()
        server.initial_camera.fov = VIEW_FOV_RAD
        server.initial_camera.position = pose.position
        server.initial_camera.look_at = pose.look_at
        for client in server.get_clients().values():
            self._frame_client(client)

    def _frame_client(self, client: viser.ClientHandle) -> None:
        """Frame one browser's camera, fitted to its canvas (a phone held upright is narrower than it is tall)."""
        camera = client.camera
        aspect = camera.image_width / camera.image_height if camera.image_height > 0 else 1.0
        with self._lock:
            pose = self._framing(aspect)
        with client.atomic():
            camera.fov = VIEW_FOV_RAD
            camera.position = pose.position
            camera.look_at = pose.look_at  # after the position: setting it moves look_at along

    def client_cameras(self) -> list[CameraPose]:
        """The camera of each connected browser, as the browser last reported it (empty before start())."""
        server = self._server
        if server is None:
            return []
        return [
            CameraPose(position=_triple(client.camera.position), look_at=_triple(client.camera.look_at))
            for client in server.get_clients().values()
        ]

    # -------------------------------------------------------------------------------------------------- updates

    def set_plan(self, xy_um: ArrayLike | None) -> None:
        """Show a planned path (N, 2) um in the drive frame, decimated for display; None clears it."""
        plan = None
        if xy_um is not None:
            plan = np.asarray(xy_um, dtype=float)
            if plan.ndim != 2 or plan.shape[1] != 2 or not np.all(np.isfinite(plan)):
                raise ValueError(f"a plan is an (N, 2) array of finite positions in um, got shape {plan.shape}")
            step = max(1, math.ceil(len(plan) / PLAN_MAX_POINTS))
            plan = np.concatenate([plan[::step], plan[-1:]]) if step > 1 else plan
        with self._lock:
            self._plan_xy_um = plan
            if self.plan is not None:
                self.plan.points = self._plan_segments()
            if plan is not None and self._server is not None:
                self._frame_everyone(self._server)  # a new scan: show it

    def set_target(self, xy_um: Sequence[float] | None) -> None:
        """Show the laser target (drive frame, um; a circle of the expected spot) or hide it with None."""
        target = None
        if xy_um is not None:
            target = _finite_pair(xy_um)
            if target is None:
                raise ValueError(f"a laser target is two finite numbers in um, got {xy_um!r}")
        with self._lock:
            if target == self._target_um:
                return
            self._target_um = target
            if self.target is not None:
                self.target.position = self._target_position()
                self.target.visible = target is not None

    def add_ablation_mark(self, xy_um: Sequence[float]) -> None:
        """Show where a pulse hit the tissue (drive frame, um: the laser spot's position when it fired)."""
        mark = _finite_pair(xy_um)
        if mark is None:
            raise ValueError(f"an ablation mark is two finite numbers in um, got {xy_um!r}")
        with self._lock:
            self._marks_um.append(mark)
            if self.marks is not None:
                self.marks.points = self._marks_points()

    def clear_trail(self) -> None:
        """Forget the measured trail (a new scan starts its own)."""
        with self._lock:
            self._trail_chunks = []
            self._live_chunk = []
            if self._server is not None:
                for handle in self._trail_handles:
                    handle.remove()
                self._trail_chunk_count += 1
                self._trail_handles = [
                    self._add_trail_handle(self._server.scene, self._trail_chunk_count, self._live_points())
                ]

    def update_from(self, telemetry_batch: Iterable[Telemetry]) -> None:
        """Apply a batch of engine telemetry samples (oldest first): trail, tip and tube, state, laser target.

        The tip and tube are set once, at the batch's newest position; every sample's measured position joins the
        trail while the instrument scans. A sample of a new scan_id clears the trail (and, attached, loads that
        scan's plan from the engine).
        """
        with self._lock:
            newest: tuple[float, float] | None = None
            new_points: list[tuple[float, float]] = []
            for sample in telemetry_batch:
                scan_id = sample.scan_id
                if scan_id is not None and scan_id != self._scan_id:
                    new_points = []  # the previous scan's, which the trail is about to forget
                    self._scan_id = scan_id
                    self.clear_trail()
                    self._load_plan(scan_id)
                self._state = sample.state
                measured = _finite_pair(sample.measured_um)
                if measured is not None:
                    newest = measured
                    if self._state in RECORDED_STATES:
                        new_points.append(measured)
                self.set_target(sample.laser.target_um)
            self._flush_trail(new_points)
            if newest is not None:
                self._tip_um = np.array(newest)
            self._show_tip()

    def _flush_trail(self, points_um: list[tuple[float, float]]) -> None:
        """Append measured points to the live chunk, freezing it into a new chunk when it is full."""
        if not points_um:
            return
        for point_mm in self.surface_points_mm(np.array(points_um)):
            self._live_chunk.append((float(point_mm[0]), float(point_mm[1]), float(point_mm[2])))
            if len(self._live_chunk) >= self._trail_chunk_points:
                self._freeze_live_chunk()
        if self.trail is not None:
            self.trail.points = _segments(self._live_points())

    def _freeze_live_chunk(self) -> None:
        chunk = self._live_points()
        self._trail_chunks.append(chunk)
        self._live_chunk = [self._live_chunk[-1]]  # the next chunk starts where this one ends: no gap in the line
        if self.trail is not None:
            self.trail.points = _segments(chunk)
        self._trail_chunk_count += 1
        if self._server is not None:
            self._trail_handles.append(
                self._add_trail_handle(self._server.scene, self._trail_chunk_count, self._live_points())
            )
        if len(self._trail_chunks) > self._trail_max_chunks:
            self._trail_chunks.pop(0)
            if len(self._trail_handles) > 1:
                self._trail_handles.pop(0).remove()

    def _show_tip(self) -> None:
        if self._server is None:
            return
        with self._server.atomic():
            tip_mm = tuple(float(v) for v in self.surface_points_mm(self._tip_um))
            vertices = self._tube_vertices_mm(self._tip_um)
            self.tube.vertices = vertices
            self.tube_outline.points = self._tube_outline_segments(vertices)
            self.tip.position = tip_mm
            self.tip_label.position = tip_mm
            text = self._label_text()
            if self.tip_label.text != text:
                self.tip_label.text = text

    def _load_plan(self, scan_id: int) -> None:
        """The planned path of the engine's scan scan_id (rebuilt from its resolved plan, which is exact). Without an
        engine the plan is the caller's (set_plan) and stays."""
        engine = self._engine
        if engine is None:
            return
        scan = engine.current_scan
        if scan is None or scan.scan_id != scan_id:
            self.set_plan(None)
            return
        self.set_plan(build_trajectory(scan.plan, self.config).xy_um)

    def _new_pulses(self, engine: Engine) -> list[tuple[float, float]]:
        """Laser spots of the pulses logged since the last look (all retained ones the first time)."""
        laser = self.config.laser
        spots = []
        for event in engine.events.events(since_seq=self._last_event_seq):
            self._last_event_seq = event.seq
            if event.code is EventCode.laser_pulse:  # its details carry probe_drive_um, where the probe was
                probe = _finite_pair(event.details.get("probe_drive_um"))
                if probe is not None:
                    spots.append((probe[0] + laser.offset_x_um, probe[1] + laser.offset_y_um))
        return spots

    def pump(self) -> int:
        """One batch from the attached engine: drain the telemetry, add new ablation marks; returns samples taken.

        The update thread calls this at rate_hz; a test on a virtual clock may call it directly.
        """
        engine, subscription = self._engine, self._telemetry
        if engine is None or subscription is None:
            raise RuntimeError("the 3D view is not attached to an engine")
        batch = []
        while (delivery := subscription.get_nowait()) is not None:
            self._telemetry_dropped += delivery.dropped_before
            batch.append(delivery.item)
        for spot in self._new_pulses(engine):
            self.add_ablation_mark(spot)
        if batch:
            self.update_from(batch)
        return len(batch)
