"""The physics world: Khepera IV-like differential-drive robots in PyBullet (no Zenoh here).

Each tick every robot executes the motion primitive ``I(u^)`` of its abstract input (a 0.2 m
translation or a quarter turn, Eq. 26-27) with closed-loop wheel control on the measured base
pose, so that it ends within ``e`` of the target cell centre and within 0.01 rad of the target
heading (the relation R of Eq. 27 and the position error ``e`` of Eq. 31), then stops and
settles.  A primitive that has not converged when the tick's time is up is reported as a relation
violation (the robot simply stops; nothing loops forever).

During every physics step the world monitors the minimum robot-robot centre distance and the
robot-robot and robot-wall contacts (PyBullet contact points with non-positive distance).  Contact
queries are only issued for pairs whose centres are close enough to touch, which is exact because
every part of a robot lies within ``r_d`` of its centre in the plane.

Speed: once every robot has finished its primitive and settled, the robots are at rest with their
wheels braked, so the rest of the tick is not stepped (``skip_idle=True``, the default); the
simulated clock still advances by ``tick_s``.  ``skip_idle=False`` steps the whole tick.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import pybullet as pb

from robot_agent.abstraction import Input, State, intended
from robot_agent.grid import Cell, GridMap
from world_sim.kinematic import validate_starts
from world_sim.model import (HEADING_TOL, Pose, WorldTickReport, check_geometry, related_state,
                             target_pose, within_error, wrap_angle)

WALL_HEIGHT = 0.1  # m
CONTACT_MARGIN = 0.005  # m: centres closer than reach + this are queried for contact points


@dataclass(frozen=True)
class KheperaBody:
    """Geometry and mass of a Khepera IV-like robot (K-Team: 140.8 mm diameter, 540 g)."""

    height: float = 0.05          # body cylinder height [m]
    clearance: float = 0.008      # body bottom above the floor [m]
    base_mass: float = 0.50       # kg (+ two 0.02 kg wheels = 0.54 kg)
    wheel_mass: float = 0.02
    wheel_radius: float = 0.021
    wheel_width: float = 0.008
    track: float = 0.105          # distance between the wheel contact points [m]
    caster_offset: float = 0.045  # front/back frictionless ball casters [m from the centre]
    caster_gap: float = 0.001     # the casters float this far above the floor, so the weight
                                  # rests on the driven wheels (4 rigid supports would share it
                                  # arbitrarily and the wheels would slip)
    com_drop: float = 0.008       # centre of mass below the axle (batteries): no pitching over
    wheel_torque: float = 0.05    # motor torque limit [N m]
    wheel_friction: float = 1.0


@dataclass(frozen=True)
class DriveGains:
    """The closed-loop primitive controller (velocity profiles with saturation).

    Along-track and heading errors are driven to zero with the time-optimal profile
    ``min(v_max, sqrt(2 a |err|))`` (finite-time arrival, unlike a pure proportional law whose
    tail is exponential), floored at a small creep speed so static friction cannot stall it.
    The cross-track error is corrected while translating by steering the heading set-point
    by ``atan(k_c * c)``, faded out over the last ``fade_m`` of the translation.
    """

    v_max: float = 0.30        # m/s body speed (the Khepera IV tops out near 0.8 m/s)
    a_max: float = 2.0         # m/s^2
    w_max: float = 4.0         # rad/s body yaw rate
    alpha_max: float = 25.0    # rad/s^2
    wheel_v_max: float = 0.40  # m/s per wheel (saturation of the wheel speed commands)
    v_creep: float = 0.01      # m/s
    w_creep: float = 0.08      # rad/s
    k_c: float = 8.0           # 1/m, cross-track steering gain
    fade_m: float = 0.03
    pos_tol: float = 0.001     # m, along-track convergence
    ang_tol: float = 0.002     # rad, heading convergence (R allows 0.01)
    drive_heading_gate: float = 0.3  # rad: translate only when the heading error is below this
    settle_s: float = 0.05     # s with zero wheel speed before the end pose is judged


def yaw_of(q: tuple[float, float, float, float]) -> float:
    """Yaw of the quaternion ``(x, y, z, w)`` in ``(-pi, pi]``."""
    x, y, z, w = q
    return wrap_angle(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def _profile(err: float, top: float, acc: float, creep: float, tol: float) -> float:
    """Signed speed towards zero error: saturated sqrt profile, creep floor, 0 inside ``tol``."""
    a = abs(err)
    if a <= tol:
        return 0.0
    return math.copysign(max(creep, min(top, math.sqrt(2.0 * acc * a))), err)


class _Robot:
    """Per-robot control state for one tick."""

    __slots__ = ("rid", "body", "state", "target", "goal", "pose", "v", "w", "cmd", "quiet_steps",
                 "reach")

    def __init__(self, rid: int, body: int, state: State, pose: Pose, reach: float) -> None:
        self.rid, self.body, self.state, self.target, self.pose = rid, body, state, state, pose
        self.goal = (pose[0], pose[1], pose[2], math.cos(pose[2]), math.sin(pose[2]))
        self.v = self.w = 0.0
        self.cmd = (0.0, 0.0)
        self.quiet_steps = 0
        self.reach = reach


class PhysicsWorld:
    """PyBullet :class:`~world_sim.model.World` with closed-loop Khepera IV-like robots."""

    def __init__(self, grid: GridMap, starts: Mapping[int, State], r_d: float, e: float,
                 tick_s: float = 1.0, gui: bool = False, dt: float = 1.0 / 240.0,
                 body: KheperaBody = KheperaBody(), gains: DriveGains = DriveGains(),
                 skip_idle: bool = True, solver_iterations: int = 10) -> None:
        check_geometry(grid, r_d, e)
        validate_starts(grid, starts)
        if tick_s <= 0 or dt <= 0:
            raise ValueError(f"tick_s ({tick_s}) and dt ({dt}) must be positive")
        if body.track / 2 + body.wheel_width / 2 > r_d or body.caster_offset > r_d:
            raise ValueError("the wheels and casters must lie inside the body radius r_d")
        self.grid, self.r_d, self.e, self.tick_s, self.dt = grid, r_d, e, tick_s, dt
        self.kb, self.gains, self.skip_idle = body, gains, skip_idle
        self.steps_per_tick = max(1, int(round(tick_s / dt)))
        self.settle_steps = max(1, int(round(gains.settle_s / dt)))
        self.sim_time_s = 0.0
        self.physics_steps = 0
        self._gui = gui
        self.cid: int | None = pb.connect(pb.GUI if gui else pb.DIRECT)
        self._kw = {"physicsClientId": self.cid}
        pb.setGravity(0, 0, -9.81, **self._kw)
        pb.setPhysicsEngineParameter(fixedTimeStep=dt, numSubSteps=0,
                                     numSolverIterations=solver_iterations,
                                     deterministicOverlappingPairs=1,
                                     contactBreakingThreshold=0.002, **self._kw)
        if gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_RENDERING, 0, **self._kw)
        self._build_floor_and_walls()
        self.robots: dict[int, _Robot] = {}
        for rid in sorted(starts):
            b = self._build_robot(starts[rid])
            self.robots[rid] = _Robot(rid, b, starts[rid], target_pose(grid, starts[rid]), r_d)
        for _ in range(int(round(0.1 / dt))):  # let the robots settle on the floor (not timed)
            pb.stepSimulation(**self._kw)
        self._read_poses()
        if gui:
            cx, cy = grid.centre(((grid.width - 1) / 2, (grid.height - 1) / 2))  # type: ignore[arg-type]
            pb.resetDebugVisualizerCamera(max(grid.width, grid.height) * grid.g, 0, -70, [cx, cy, 0],
                                          **self._kw)
            pb.configureDebugVisualizer(pb.COV_ENABLE_RENDERING, 1, **self._kw)

    # -- construction -------------------------------------------------------------------------
    def _visual(self, shape: int, rgba: list[float], **kw) -> int:
        return pb.createVisualShape(shape, rgbaColor=rgba, **kw, **self._kw) if self._gui else -1

    def _build_floor_and_walls(self) -> None:
        kw, g = self._kw, self.grid
        plane = pb.createCollisionShape(pb.GEOM_PLANE, **kw)
        self.floor = pb.createMultiBody(0, plane, **kw)
        pb.changeDynamics(self.floor, -1, lateralFriction=1.0, **kw)
        self.walls: set[int] = set()
        # For each free cell, the squares of its non-free 8-neighbours (a robot in the cell can
        # only reach those, as r_d + margin < g/2 + g); cells far from walls map to nothing.
        self._wall_near: dict[Cell, list[tuple[float, float, float, float]]] = {}
        h = g.g / 2
        for c in g.free_cells():
            near = []
            for nx in (c[0] - 1, c[0], c[0] + 1):
                for ny in (c[1] - 1, c[1], c[1] + 1):
                    if not g.is_free((nx, ny)):
                        ox, oy = g.centre((nx, ny))
                        near.append((ox - h, ox + h, oy - h, oy + h))
            if near:
                self._wall_near[c] = near
        for (x0, y0), (x1, y1) in _wall_boxes(g):
            (ax, ay), (bx, by) = g.centre((x0, y0)), g.centre((x1, y1))
            half = [(bx - ax + g.g) / 2, (by - ay + g.g) / 2, WALL_HEIGHT / 2]
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, **kw)
            vis = self._visual(pb.GEOM_BOX, [0.45, 0.45, 0.5, 1], halfExtents=half)
            self.walls.add(pb.createMultiBody(0, col, vis, [(ax + bx) / 2, (ay + by) / 2,
                                                            WALL_HEIGHT / 2], **kw))

    def _build_robot(self, state: State) -> int:
        kb, kw, r_d = self.kb, self._kw, self.r_d
        cr = kb.wheel_radius / 2  # caster ball radius
        caster_z = -kb.wheel_radius + kb.caster_gap + cr
        body_z = -kb.wheel_radius + kb.clearance + kb.height / 2  # relative to the axle
        base = pb.createCollisionShapeArray(
            [pb.GEOM_CYLINDER, pb.GEOM_SPHERE, pb.GEOM_SPHERE], radii=[r_d, cr, cr],
            lengths=[kb.height, 0, 0],
            collisionFramePositions=[[0, 0, body_z], [kb.caster_offset, 0, caster_z],
                                     [-kb.caster_offset, 0, caster_z]], **kw)
        axle_q = pb.getQuaternionFromEuler([math.pi / 2, 0, 0])
        wheel = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=kb.wheel_radius,
                                        height=kb.wheel_width, collisionFrameOrientation=axle_q, **kw)
        vis_base = self._visual(pb.GEOM_CYLINDER, [0.9, 0.8, 0.2, 1], radius=r_d, length=kb.height,
                                visualFramePosition=[0, 0, body_z])
        vis_wheel = self._visual(pb.GEOM_CYLINDER, [0.1, 0.1, 0.1, 1], radius=kb.wheel_radius,
                                 length=kb.wheel_width, visualFrameOrientation=axle_q)
        x, y, th = target_pose(self.grid, state)
        b = pb.createMultiBody(
            kb.base_mass, base, vis_base, [x, y, kb.wheel_radius], pb.getQuaternionFromEuler([0, 0, th]),
            baseInertialFramePosition=[0, 0, -kb.com_drop],
            linkMasses=[kb.wheel_mass] * 2, linkCollisionShapeIndices=[wheel] * 2,
            linkVisualShapeIndices=[vis_wheel] * 2,
            linkPositions=[[0, kb.track / 2, 0], [0, -kb.track / 2, 0]],  # 0 left, 1 right
            linkOrientations=[[0, 0, 0, 1]] * 2, linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_REVOLUTE] * 2, linkJointAxis=[[0, 1, 0]] * 2, **kw)
        # Frictionless ball casters (and body), high-friction driven wheels.
        pb.changeDynamics(b, -1, lateralFriction=0.0, spinningFriction=0.0, rollingFriction=0.0, **kw)
        for j in (0, 1):
            pb.changeDynamics(b, j, lateralFriction=kb.wheel_friction, spinningFriction=0.0,
                              rollingFriction=0.0, **kw)
        self._wheels(b, 0.0, 0.0)
        return b

    # -- sensing and actuation ----------------------------------------------------------------
    def _wheels(self, body: int, left: float, right: float) -> None:
        r = self.kb.wheel_radius
        pb.setJointMotorControlArray(body, [0, 1], pb.VELOCITY_CONTROL,
                                     targetVelocities=[left / r, right / r],
                                     forces=[self.kb.wheel_torque] * 2, **self._kw)

    def _read_poses(self) -> None:
        d = self.kb.com_drop  # the base frame reported is the centre of mass: shift to the axle
        for r in self.robots.values():
            (x, y, _), (qx, qy, qz, qw) = pb.getBasePositionAndOrientation(r.body, **self._kw)
            r.pose = (x + 2 * d * (qx * qz + qw * qy), y + 2 * d * (qy * qz - qw * qx),
                      yaw_of((qx, qy, qz, qw)))

    def poses(self) -> dict[int, Pose]:
        return {i: r.pose for i, r in self.robots.items()}

    # -- control ------------------------------------------------------------------------------
    def _errors(self, r: _Robot) -> tuple[float, float, float]:
        """(along-track s, cross-track c, heading error) of ``r`` w.r.t. its target pose."""
        tx, ty, tth, ct, st = r.goal
        x, y, th = r.pose
        dx, dy = tx - x, ty - y
        return dx * ct + dy * st, -dx * st + dy * ct, wrap_angle(tth - th)

    def _control(self, r: _Robot) -> tuple[float, float]:
        """Body speeds (v, w) for one control step, with acceleration limits."""
        gn, dt = self.gains, self.dt
        s, c, eth = self._errors(r)
        converged = abs(s) <= gn.pos_tol and abs(eth) <= gn.ang_tol
        if converged:
            return 0.0, 0.0
        # Steer towards the target line while translating: c > 0 means the line lies to the
        # left of the target heading; driving forwards turn left, driving backwards turn right.
        fade = min(1.0, abs(s) / gn.fade_m) if abs(s) > gn.pos_tol else 0.0
        eth_cmd = wrap_angle(eth + math.copysign(1.0, s) * math.atan(gn.k_c * c) * fade)
        v_t = _profile(s, gn.v_max, gn.a_max, gn.v_creep, gn.pos_tol)
        if abs(eth) > gn.drive_heading_gate:
            v_t = 0.0
        w_t = _profile(eth_cmd, gn.w_max, gn.alpha_max, gn.w_creep, gn.ang_tol if fade == 0 else gn.ang_tol / 4)
        # Acceleration limits apply to speeding up only; the profiles already brake in time.
        v = v_t if abs(v_t) <= abs(r.v) else max(r.v - gn.a_max * dt, min(r.v + gn.a_max * dt, v_t))
        w = w_t if abs(w_t) <= abs(r.w) else max(r.w - gn.alpha_max * dt, min(r.w + gn.alpha_max * dt, w_t))
        return v, w

    def _drive(self, r: _Robot, v: float, w: float) -> None:
        half = self.kb.track / 2
        left, right = v - w * half, v + w * half
        peak = max(abs(left), abs(right))
        if peak > self.gains.wheel_v_max:  # saturate, keeping the curvature
            k = self.gains.wheel_v_max / peak
            left, right, v, w = left * k, right * k, v * k, w * k
        r.v, r.w = v, w
        if (left, right) != r.cmd:
            self._wheels(r.body, left, right)
            r.cmd = (left, right)

    # -- monitoring ---------------------------------------------------------------------------
    def _monitor(self, min_d: float, robot_contacts: set, wall_contacts: set) -> float:
        rs = list(self.robots.values())
        kw = self._kw
        for a in range(len(rs)):
            ra = rs[a]
            xa, ya = ra.pose[0], ra.pose[1]
            for b in range(a + 1, len(rs)):
                rb = rs[b]
                d = math.hypot(xa - rb.pose[0], ya - rb.pose[1])
                if d < min_d:
                    min_d = d
                if d < ra.reach + rb.reach + CONTACT_MARGIN and any(
                        cp[8] <= 0.0 for cp in pb.getContactPoints(ra.body, rb.body, **kw)):
                    robot_contacts.add((min(ra.rid, rb.rid), max(ra.rid, rb.rid)))
            if self._near_wall(xa, ya, ra.reach + CONTACT_MARGIN) and any(
                    cp[2] in self.walls and cp[8] <= 0.0 for cp in pb.getContactPoints(ra.body, **kw)):
                wall_contacts.add(ra.rid)
        return min_d

    def _near_wall(self, x: float, y: float, reach: float) -> bool:
        """True when a wall (obstacle or off-map cell) is within ``reach`` of ``(x, y)``."""
        cell = self.grid.cell_of(x, y)
        if not self.grid.is_free(cell):
            return True  # a centre inside a wall cell: certainly worth a contact query
        for x0, x1, y0, y1 in self._wall_near.get(cell, ()):
            if math.hypot(max(0.0, x0 - x, x - x1), max(0.0, y0 - y, y - y1)) < reach:
                return True
        return False

    # -- the tick -----------------------------------------------------------------------------
    def execute(self, commands: Mapping[int, Input]) -> WorldTickReport:
        """Execute one primitive per robot (STAY for robots not in ``commands``)."""
        if self.cid is None:
            raise RuntimeError("the physics world is closed")
        for rid in commands:
            if rid not in self.robots:
                raise KeyError(f"command for unknown robot {rid}")
        for r in self.robots.values():
            r.target = intended(r.state, commands.get(r.rid, Input.STAY))
            tx, ty, tth = target_pose(self.grid, r.target)
            r.goal = (tx, ty, tth, math.cos(tth), math.sin(tth))
            r.quiet_steps = 0
        rc: set[tuple[int, int]] = set()
        wc: set[int] = set()
        min_d = self._monitor(math.inf, rc, wc)  # the start of the tick counts too
        control_until = self.steps_per_tick - self.settle_steps
        steps = 0
        for k in range(self.steps_per_tick):
            if self.skip_idle and all(r.quiet_steps >= self.settle_steps for r in self.robots.values()):
                break  # every robot converged and settled: the world is at rest
            for r in self.robots.values():
                # Closed loop all tick long: a settled robot keeps holding its target pose.
                v, w = self._control(r) if k < control_until else (0.0, 0.0)
                self._drive(r, v, w)
                r.quiet_steps = r.quiet_steps + 1 if v == 0.0 and w == 0.0 else 0
            pb.stepSimulation(**self._kw)
            steps += 1
            self._read_poses()
            min_d = self._monitor(min_d, rc, wc)
        self.physics_steps += steps
        self.sim_time_s += self.tick_s
        violations = []
        for r in self.robots.values():
            r.state = r.target
            if not within_error(self.grid, r.pose, r.target, self.e):
                violations.append(r.rid)
        poses = self.poses()
        return WorldTickReport(
            poses=poses, cells={i: related_state(self.grid, p) for i, p in poses.items()},
            min_distance_m=min_d, robot_contacts=tuple(sorted(rc)), wall_contacts=tuple(sorted(wc)),
            relation_violations=tuple(violations), sim_time_s=self.sim_time_s)

    def close(self) -> None:
        if self.cid is not None:
            pb.disconnect(**self._kw)
            self.cid = None

    def __enter__(self) -> "PhysicsWorld":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _wall_boxes(grid: GridMap) -> list[tuple[Cell, Cell]]:
    """Wall boxes as (first cell, last cell) runs: obstacle cells merged along rows, plus a
    one-cell-thick boundary ring just outside the map."""
    boxes: list[tuple[Cell, Cell]] = []
    for y in range(grid.height):
        x = 0
        while x < grid.width:
            if (x, y) in grid.obstacles:
                x0 = x
                while x + 1 < grid.width and (x + 1, y) in grid.obstacles:
                    x += 1
                boxes.append(((x0, y), (x, y)))
            x += 1
    w, h = grid.width, grid.height
    boxes += [((-1, -1), (w, -1)), ((-1, h), (w, h)), ((-1, 0), (-1, h - 1)), ((w, 0), (w, h - 1))]
    return boxes


__all__ = ["PhysicsWorld", "KheperaBody", "DriveGains", "HEADING_TOL", "yaw_of"]
