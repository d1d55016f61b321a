"""The simulated bench: the table, the Panda and the overhead camera in PyBullet, the jacket in
our position-based cloth solver (:mod:`topofold_sim.cloth`), stepped at the physics rate and read
out at the control rate.

Parts are small classes composed by :class:`Bench`: :class:`Arm` (kinematic joint integration
under the Panda's limits), :class:`Grasp` (pins cloth vertices near the fingertips and carries
them with the grasp point), :class:`Cloth` (the solver's state and its painter). PyBullet's own
mass-spring cloth exploded in folds here (see :mod:`topofold_sim.cloth`); PyBullet draws the
table and the arm, and the cloth is drawn from the label raster (:mod:`topofold_sim.render`).
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data

from topofold_sim import panda
from topofold_sim.appearance import DEFAULT_APPEARANCE, Appearance
from topofold_sim.camera import CameraConfig
from topofold_sim.cloth import ClothConfig, PBDCloth
from topofold_sim.errors import SimError
from topofold_sim.garment import JacketMesh
from topofold_sim.labels import rasterize_cloth
from topofold_sim.raster import Raster
from topofold_sim.render import ClothPainter, composite


@dataclass(frozen=True)
class GraspConfig:
    """Cloth vertices within ``pin_radius_m`` of the grasp point (horizontally) and
    ``pin_height_m`` of it (vertically) are pinned when closing."""

    # The patch a pinch holds: the fabric the closing fingertips gather (the Franka Hand opens
    # 8 cm) and clamp between 2 cm pads, which holds the patch's orientation too. On the
    # 2.5 cm mesh, 3 cm takes the grasped vertex and its ring of neighbours. 12 mm took one
    # vertex at a corner (a ball joint the flap swung about; seed 3's body fold sprang back
    # open on release): `topofold bench fold --seeds 0..19` folded 9 of 20 jackets with it
    # (open loop 7), 14 of 20 with 3 cm (open loop 9; README, "The whole fold").
    pin_radius_m: float = 0.03
    # Fabric this far above or below the fingertips is not reached (a gripper closing 16 mm
    # above a single layer takes nothing).
    pin_height_m: float = 0.012
    min_pinned_vertices: int = 1
    # Pin the fabric stack within the radius down to this depth below its top: what a pinch
    # from above takes (both layers of a cuff; at the hem the back and both front halves).
    top_layer_only: bool = True
    top_layer_depth_m: float = 0.015


@dataclass(frozen=True)
class SimConfig:
    """Rates and parts of the bench."""

    physics_dt_s: float = 1.0 / 240.0
    control_hz: float = 30.0
    cloth: ClothConfig = field(default_factory=ClothConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_vertex_speed_m_s: float = 3.0  # above this the cloth is declared exploded
    # where the arm stands on the table (a cell's own: topofold calibrate robot)
    robot_base: panda.BasePose = field(default_factory=panda.BasePose)

    def __post_init__(self) -> None:
        steps = 1.0 / (self.control_hz * self.physics_dt_s)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise SimError(f"control period 1/{self.control_hz} s must be a whole number of "
                           f"physics steps of {self.physics_dt_s} s")

    @property
    def substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.physics_dt_s))


@dataclass(frozen=True)
class LimitReport:
    """What the arm had to clamp in one control period."""

    velocity_clamped: tuple[int, ...] = ()
    position_clamped: tuple[int, ...] = ()


class Arm:
    """The Panda, moved kinematically: q <- clamp(q + clamp(qd) dt) every physics step."""

    def __init__(self, client: int, urdf: Path | None = None,
                 base: panda.BasePose | None = None) -> None:
        self._client = client
        self.base = base or panda.BasePose()
        self.body = p.loadURDF(str(urdf or panda.urdf_path()), list(self.base.xyz_m),
                               p.getQuaternionFromEuler(list(self.base.rpy_rad)),
                               useFixedBase=True, physicsClientId=client)
        self.q = np.array(panda.HOME_Q_RAD, dtype=float)
        self.qd = np.zeros(panda.NUM_JOINTS)
        self.fingers_open = True
        # The arm is moved kinematically (teleported every physics step): a teleported link
        # inside the cloth makes the self-colliding solver explode, so the arm collides with
        # nothing; it acts on the cloth only through the grasp, and the camera still sees it.
        for link in range(-1, p.getNumJoints(self.body, physicsClientId=client)):
            p.setCollisionFilterGroupMask(self.body, link, 0, 0, physicsClientId=client)
        self._apply()

    @property
    def client(self) -> int:
        return self._client

    def reset(self, q: np.ndarray | None = None) -> None:
        self.q = np.array(panda.HOME_Q_RAD if q is None else q, dtype=float)
        self.qd = np.zeros(panda.NUM_JOINTS)
        self._apply()

    def command(self, qd: np.ndarray) -> LimitReport:
        """Take a joint velocity command (rad/s), clamped to the velocity limits."""
        limited = np.clip(qd, -panda.QD_MAX_RAD_S, panda.QD_MAX_RAD_S)
        clamped = tuple(int(i) for i in np.nonzero(limited != qd)[0])
        self.qd = limited
        return LimitReport(velocity_clamped=clamped)

    def integrate(self, dt_s: float) -> tuple[int, ...]:
        """Advance the joints by dt; joints that hit a position limit stop there."""
        q_new = self.q + self.qd * dt_s
        clipped = np.clip(q_new, panda.Q_MIN_RAD, panda.Q_MAX_RAD)
        hit = tuple(int(i) for i in np.nonzero(clipped != q_new)[0])
        self.qd[list(hit)] = 0.0
        self.q = clipped
        self._apply()
        return hit

    def set_fingers(self, open_: bool) -> None:
        self.fingers_open = open_
        self._apply()

    def _apply(self) -> None:
        for j in range(panda.NUM_JOINTS):
            p.resetJointState(self.body, j, float(self.q[j]), float(self.qd[j]),
                              physicsClientId=self._client)
        width = panda.FINGER_OPEN_M if self.fingers_open else 0.0
        for j in panda.FINGER_JOINTS:
            p.resetJointState(self.body, j, width, physicsClientId=self._client)

    def grasp_point(self) -> np.ndarray:
        """Position of the point between the fingertips, table frame (m)."""
        state = p.getLinkState(self.body, panda.GRASP_LINK, computeForwardKinematics=True,
                               physicsClientId=self._client)
        return np.array(state[4])


class Cloth:
    """The jacket: the solver's state (vertex order is the mesh's) and how it is drawn."""

    def __init__(self, mesh: JacketMesh, positions: np.ndarray, cfg: ClothConfig,
                 look: Appearance) -> None:
        self.mesh = mesh
        self.solver = PBDCloth(mesh.triangles, mesh.rest, positions, cfg)
        self.painter = ClothPainter(mesh, look)

    def positions(self) -> np.ndarray:
        """[N, 3] vertex positions, table frame (m) (a copy)."""
        return self.solver.x.copy()


class Grasp:
    """Pins the cloth vertices near the grasp point and carries them with it, keeping their
    offsets (a pinch: the fabric between the fingertips moves with them)."""

    def __init__(self, cfg: GraspConfig) -> None:
        self._cfg = cfg
        self.pinned: np.ndarray = np.zeros(0, dtype=np.int64)
        self._offsets = np.zeros((0, 3))

    @property
    def closed(self) -> bool:
        return len(self.pinned) > 0

    def select(self, positions: np.ndarray, point: np.ndarray) -> np.ndarray:
        """The vertices a close at ``point`` takes."""
        if self._cfg.top_layer_only:
            near = np.nonzero(np.linalg.norm(positions[:, :2] - point[:2], axis=1)
                              <= self._cfg.pin_radius_m)[0]
            near = near[np.abs(positions[near, 2] - point[2]) <= self._cfg.pin_height_m]
            if len(near):
                top = positions[near, 2].max()
                near = near[positions[near, 2] >= top - self._cfg.top_layer_depth_m]
            return near
        return np.nonzero(np.linalg.norm(positions - point, axis=1)
                          <= self._cfg.pin_radius_m)[0]

    def close(self, cloth: Cloth, point: np.ndarray, vertices: np.ndarray | None = None) -> int:
        """Pin the vertices within the pin radius of ``point`` (or ``vertices``); how many."""
        if self.closed:
            return len(self.pinned)
        pos = cloth.solver.x
        near = self.select(pos, point) if vertices is None else np.asarray(vertices, np.int64)
        if len(near) < self._cfg.min_pinned_vertices:
            return 0
        self.pinned = near
        self._offsets = pos[near] - point
        cloth.solver.pin(near, pos[near])
        return len(near)

    def follow(self, cloth: Cloth, point: np.ndarray) -> None:
        if self.closed:
            cloth.solver.pin(self.pinned, point + self._offsets)

    def open(self, cloth: Cloth | None) -> None:
        if cloth is not None:
            cloth.solver.unpin()
        self.pinned = np.zeros(0, dtype=np.int64)
        self._offsets = np.zeros((0, 3))


@dataclass(frozen=True)
class Frame:
    """One camera frame: ``rgb`` [H, W, 3] uint8, ``depth_m`` [H, W] float32 along the optical
    axis, ``segmentation`` [H, W] PyBullet body id per pixel (-1 background,
    ``render.CLOTH_SEGMENTATION_ID`` for the cloth)."""

    rgb: np.ndarray
    depth_m: np.ndarray
    segmentation: np.ndarray


class Bench:
    """Table, Panda, jacket, grasp and camera in one PyBullet DIRECT client.

    | call | in | out |
    | --- | --- | --- |
    | ``load_cloth(mesh, positions)`` | mesh, [N, 3] m | — |
    | ``step(qd, close)`` | 7 joint velocities rad/s, gripper bool | LimitReport |
    | ``render()`` | — | Frame (rgb8, depth m, segmentation) |
    | ``cloth_positions()`` | — | [N, 3] m, table frame |
    """

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg or SimConfig()
        self._client = p.connect(p.DIRECT)
        self._workdir = tempfile.TemporaryDirectory(prefix="topofold_sim_")
        # PyBullet simulates nothing here (the arm is kinematic, the cloth is ours): it holds
        # the arm's kinematics and draws the table and the arm.
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)
        self.arm = Arm(self._client, panda.drawing_urdf(Path(self._workdir.name)),
                       self.cfg.robot_base)
        for link in range(-1, p.getNumJoints(self.arm.body, physicsClientId=self._client)):
            grey = 0.25 if link >= panda.HAND_LINK else 0.92  # Franka white, dark hand
            p.changeVisualShape(self.arm.body, link, rgbaColor=[grey, grey, grey, 1.0],
                                physicsClientId=self._client)
        self._background: tuple[tuple, Frame] | None = None
        self.grasp = Grasp(self.cfg.grasp)
        self.cloth: Cloth | None = None
        self.cloth_frozen = False  # see physics_step
        self.sim_time_s = 0.0
        self._view, self._proj = self.cfg.camera.pybullet_matrices()
        self._light = list(DEFAULT_APPEARANCE.light_direction)
        self._table: Frame = self._capture_table(DEFAULT_APPEARANCE)

    def close(self) -> None:
        if p.isConnected(self._client):
            p.disconnect(self._client)
        self._workdir.cleanup()

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def load_cloth(self, mesh: JacketMesh, positions: np.ndarray,
                   look: Appearance = DEFAULT_APPEARANCE) -> Cloth:
        if self.cloth is not None:
            raise SimError("a cloth is already loaded; make a new Bench per episode")
        self.cloth = Cloth(mesh, positions, self.cfg.cloth, look)
        self.set_appearance(look)
        return self.cloth

    def set_appearance(self, look: Appearance) -> None:
        """Garment texture, table colour and light direction for the following renders."""
        self._light = list(look.light_direction)
        self._table = self._capture_table(look)
        self._background = None
        if self.cloth is not None:
            self.cloth.painter = ClothPainter(self.cloth.mesh, look)

    def cloth_positions(self) -> np.ndarray:
        if self.cloth is None:
            raise SimError("no cloth loaded")
        return self.cloth.positions()

    def physics_step(self) -> None:
        """One physics step of the cloth with the grasped vertices following the arm (time
        only, the cloth where it is, once ``cloth_frozen``: set when the solver blew up)."""
        if self.cloth is None:
            raise SimError("no cloth loaded")
        if not self.cloth_frozen:
            self.grasp.follow(self.cloth, self.arm.grasp_point())
            self.cloth.solver.step(self.cfg.physics_dt_s)
        self.sim_time_s += self.cfg.physics_dt_s

    def step(self, qd: np.ndarray, close_gripper: bool) -> LimitReport:
        """Advance one control period under a joint-velocity command and a gripper command."""
        if qd.shape != (panda.NUM_JOINTS,) or not np.all(np.isfinite(qd)):
            raise SimError(f"joint velocity command must be 7 finite numbers, got {qd!r}")
        report = self.arm.command(qd)
        if close_gripper and not self.grasp.closed and self.cloth is not None:
            self.arm.set_fingers(open_=False)
            self.grasp.close(self.cloth, self.arm.grasp_point())
        elif not close_gripper and (self.grasp.closed or not self.arm.fingers_open):
            self.grasp.open(self.cloth)
            self.arm.set_fingers(open_=True)
        hit: set[int] = set()
        for _ in range(self.cfg.substeps):
            hit.update(self.arm.integrate(self.cfg.physics_dt_s))
            if self.cloth is not None:
                self.physics_step()
            else:
                self.sim_time_s += self.cfg.physics_dt_s
        return LimitReport(velocity_clamped=report.velocity_clamped,
                           position_clamped=tuple(sorted(hit)))

    def render(self, raster: Raster | None = None) -> Frame:
        """The camera frame: PyBullet's table and arm with the cloth drawn over them where it
        is nearer (``raster``: the cloth's raster of the current positions, if already made)."""
        background = self.render_background()
        if self.cloth is None:
            return background
        pos = self.cloth.solver.x
        if raster is None:
            raster = rasterize_cloth(self.cloth.mesh, pos, self.cfg.camera)
        cloth = self.cloth.painter.paint(raster, pos)
        rgb, depth, seg = composite(background.rgb, background.depth_m,
                                    background.segmentation, cloth)
        return Frame(rgb=rgb, depth_m=depth, segmentation=seg)

    def render_background(self) -> Frame:
        """The table with the arm over it; reused while the arm stands still. TinyRenderer
        draws only the arm (the table plane alone cost it ~11 ms a frame): the table's pixels
        come from one picture of it taken when the look is set."""
        key = (tuple(np.round(self.arm.q, 9)), self.arm.fingers_open)
        if self._background is not None and self._background[0] == key:
            return self._background[1]
        arm = self._tiny_render()
        hit = arm.segmentation >= 0
        frame = Frame(rgb=np.where(hit[..., None], arm.rgb, self._table.rgb),
                      depth_m=np.where(hit, arm.depth_m, self._table.depth_m),
                      segmentation=np.where(hit, arm.segmentation, self._table.segmentation))
        self._background = (key, frame)
        return frame

    def _capture_table(self, look: Appearance) -> Frame:
        """The table alone under this look's colour and light, photographed with the arm at
        its home pose (out of view), then taken out of the world."""
        table = p.loadURDF("plane.urdf", physicsClientId=self._client)
        p.changeVisualShape(table, -1, rgbaColor=[*look.table_rgb, 1.0], textureUniqueId=-1,
                            physicsClientId=self._client)
        q, qd = self.arm.q.copy(), self.arm.qd.copy()
        self.arm.reset()
        frame = self._tiny_render()
        self.arm.q, self.arm.qd = q, qd
        self.arm.reset(q)
        self.arm.qd = qd
        p.removeBody(table, physicsClientId=self._client)
        if (frame.segmentation != table).any():
            raise SimError("the arm's home pose is in the camera's view: the table picture "
                           "needs an unobstructed view (check panda.HOME_Q_RAD)")
        return Frame(rgb=frame.rgb, depth_m=frame.depth_m,
                     segmentation=np.full_like(frame.segmentation, -1))

    def _tiny_render(self) -> Frame:
        cam = self.cfg.camera
        _, _, rgba, zbuf, seg = p.getCameraImage(
            cam.width_px, cam.height_px, self._view, self._proj, lightDirection=self._light,
            shadow=0, renderer=p.ER_TINY_RENDERER, physicsClientId=self._client)
        rgb = np.reshape(np.asarray(rgba, dtype=np.uint8), (cam.height_px, cam.width_px, 4))
        depth = cam.depth_from_buffer(np.reshape(np.asarray(zbuf, dtype=np.float32),
                                                 (cam.height_px, cam.width_px)))
        seg = np.reshape(np.asarray(seg, dtype=np.int32), (cam.height_px, cam.width_px))
        return Frame(rgb=np.ascontiguousarray(rgb[:, :, :3]),
                     depth_m=depth.astype(np.float32), segmentation=seg)

    def max_cloth_speed_m_s(self, previous: np.ndarray, dt_s: float) -> float:
        return float(np.linalg.norm(self.cloth_positions() - previous, axis=1).max() / dt_s)


def rotation_z(theta_rad: float) -> np.ndarray:
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def drag_pinned(bench: Bench, vertices: np.ndarray, path_m: np.ndarray,
                speed_m_s: float) -> None:
    """Pin ``vertices`` and move them along ``path_m`` [K, 3] (table frame) at ``speed_m_s``,
    then release: a hand that is not the arm, for setting up scenarios."""
    if bench.cloth is None:
        raise SimError("no cloth loaded")
    if bench.grasp.closed:
        raise SimError("the arm's grasp is closed; open it before a scripted drag")
    solver = bench.cloth.solver
    start = solver.x[vertices].mean(axis=0)
    offsets = solver.x[vertices] - start
    dt = bench.cfg.physics_dt_s
    points = np.vstack([start, path_m])
    for a, b in zip(points[:-1], points[1:], strict=True):
        steps = max(1, int(np.ceil(np.linalg.norm(b - a) / (speed_m_s * dt))))
        for k in range(1, steps + 1):
            solver.pin(vertices, a + (b - a) * k / steps + offsets)
            solver.step(dt)
            bench.sim_time_s += dt
    solver.unpin()


def slide_cloth(bench: Bench, shift_xy_m: np.ndarray, rotation_rad: float) -> None:
    """Slide the garment on the table as a hand would, without creasing it: turned by
    ``rotation_rad`` about its centroid and moved by ``shift_xy_m`` [2] (a disturbance the
    plan did not foresee, for ``topofold bench fold --disturb``)."""
    if bench.cloth is None:
        raise SimError("no cloth loaded")
    if bench.grasp.closed:
        raise SimError("the arm's grasp is closed; open it before sliding the cloth")
    shift = np.array([float(shift_xy_m[0]), float(shift_xy_m[1]), 0.0])
    bench.cloth.solver.move_rigidly(rotation_z(rotation_rad), shift)
