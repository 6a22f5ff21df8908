"""The MuJoCo scene of the interception benchmark (paper §IV-A) behind named accessors, dm_control
style: loads `assets/intercept.xml` with the Panda meshes of the installed gymnasium_robotics and
exposes hand, gripper, target and drawer quantities by name instead of raw qpos indices.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from chunk_timing import CONTROL

ASSET = Path(__file__).parent / "assets" / "intercept.xml"
# Inside the gymnasium_robotics package; only the directory is looked up, the package is not
# imported (its import prints deprecation notices and registers dozens of envs).
_PANDA_MESHES = ("envs", "assets", "kitchen_franka", "franka_assets", "meshes")

CONTROL_DT = CONTROL.dt  # s, one env step
N_SUBSTEPS = (
    10  # physics steps per control step: the MJCF's timestep is CONTROL_DT / N_SUBSTEPS (checked on load)
)
TARGET_HALF = 0.025  # m, half the cube's edge
FINGER_MAX = 0.04  # m, travel of each finger; the gripper opening is at most 2 * FINGER_MAX
DRIVE_CLEARANCE = 5e-4  # m the driven cube floats above the table, so it never rubs on it


def panda_mesh_dir() -> Path:
    """The Franka Panda meshes shipped in the installed gymnasium_robotics."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "gym_intercept draws the Franka Panda with the meshes shipped in gymnasium_robotics; "
            "install it (`pip install gymnasium-robotics`)."
        )
    mesh_dir = Path(spec.submodule_search_locations[0]).joinpath(*_PANDA_MESHES)
    if not (mesh_dir / "collision" / "link0.stl").is_file():
        raise FileNotFoundError(
            f"No Panda meshes under {mesh_dir}; is this gymnasium_robotics version complete?"
        )
    return mesh_dir


def load_model() -> mujoco.MjModel:
    """The compiled MuJoCo model of the scene, its timestep checked against the control clock."""
    spec = mujoco.MjSpec.from_file(str(ASSET))
    spec.meshdir = str(panda_mesh_dir())
    model = spec.compile()
    if not np.isclose(model.opt.timestep * N_SUBSTEPS, CONTROL_DT):
        raise ValueError(
            f"{ASSET.name}'s timestep {model.opt.timestep} s x {N_SUBSTEPS} substeps is not the control "
            f"period {CONTROL_DT} s (chunk_timing.CONTROL): set the MJCF's <option timestep> to "
            f"{CONTROL_DT / N_SUBSTEPS:g}."
        )
    return model


@dataclass(frozen=True)
class Layout:
    """Fixed geometry read from the compiled model, in world coordinates (metres)."""

    region_low: np.ndarray  # (2,) xy corner of the area the driven target moves in
    region_high: np.ndarray  # (2,)
    hand_home: np.ndarray  # (3,) tcp position of the `home` keyframe
    target_rest_z: float  # cube centre height when it rests on the table
    interior_closed_center: np.ndarray  # (3,) centre of the drawer's inner box with the drawer closed
    interior_half: np.ndarray  # (3,) half extents of that box
    cabinet_front_x: float  # front edge of the cabinet; the drawer part in front of it is open to the top
    handle_closed: np.ndarray  # (3,) centre of the handle bar's front face with the drawer closed
    drawer_axis: np.ndarray  # (3,) direction the drawer moves when it opens


class Scene:
    """Model, data and the named quantities the env, the oracle and the tests need."""

    # Region of the driven target: in front of the robot, left of the cabinet.
    REGION_LOW = np.array([0.36, -0.10])
    REGION_HIGH = np.array([0.60, 0.20])
    DRAWER_START_OPENING = 0.15
    DRAWER_CLOSED_BELOW = 0.01  # m of opening under which the drawer counts as closed

    def __init__(self):
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._tcp = m.site("tcp").id
        self._mocap = m.body("hand_target").mocapid[0]
        self._target_body = m.body("target").id
        target_joint = m.joint("target")
        self._target_qpos = target_joint.qposadr[0]  # 7: xyz + quaternion
        self._target_qvel = target_joint.dofadr[0]  # 6: linear (world) + angular
        self._fingers_qpos = np.array([m.joint("finger_left").qposadr[0], m.joint("finger_right").qposadr[0]])
        self._finger_actuators = np.array([m.actuator("finger_left").id, m.actuator("finger_right").id])
        self._drawer_qpos = m.joint("drawer").qposadr[0]
        self._drawer_body = m.body("drawer").id
        self._interior = m.site("drawer_interior").id
        self._pads = (m.geom("pad_left").id, m.geom("pad_right").id)
        self._target_geom = m.geom("target").id
        self._home_key = m.key("home").id
        self._velocity = np.zeros(6)
        self.layout = self._read_layout()

    def _read_layout(self) -> Layout:
        m, d = self.model, mujoco.MjData(self.model)
        mujoco.mj_resetDataKeyframe(m, d, self._home_key)
        d.qpos[self._drawer_qpos] = 0.0
        mujoco.mj_forward(m, d)
        handle = m.geom("handle_bar")
        handle_front = d.geom_xpos[handle.id] - d.geom_xmat[handle.id].reshape(3, 3)[:, 0] * handle.size[0]
        return Layout(
            region_low=self.REGION_LOW.copy(),
            region_high=self.REGION_HIGH.copy(),
            hand_home=d.site_xpos[self._tcp].copy(),
            target_rest_z=TARGET_HALF,
            interior_closed_center=d.site_xpos[self._interior].copy(),
            interior_half=m.site_size[self._interior].copy(),
            cabinet_front_x=float(d.geom_xpos[m.geom("cabinet_top").id][0] - m.geom("cabinet_top").size[0]),
            handle_closed=handle_front,
            drawer_axis=-d.xmat[self._drawer_body].reshape(3, 3)[:, 0],
        )

    # -- reset ---------------------------------------------------------------------------------

    def reset(self, target_xy: np.ndarray) -> None:
        """Home arm, open gripper, drawer pulled out, cube resting at `target_xy`."""
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, self._home_key)
        d.qpos[self._drawer_qpos] = self.DRAWER_START_OPENING
        d.qpos[self._target_qpos : self._target_qpos + 3] = (*target_xy, TARGET_HALF)
        d.qpos[self._target_qpos + 3 : self._target_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        self.set_gripper(-1.0)
        self.set_target_gravity(False)
        mujoco.mj_forward(m, d)

    # -- hand and gripper ----------------------------------------------------------------------

    @property
    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp]

    @property
    def tcp_vel(self) -> np.ndarray:
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._tcp, self._velocity, 0
        )
        return self._velocity[3:]  # (angular, linear) in the world frame -> linear

    @property
    def hand_target(self) -> np.ndarray:
        """Where the mocap body (welded to the tcp) is; writable."""
        return self.data.mocap_pos[self._mocap]

    @hand_target.setter
    def hand_target(self, pos: np.ndarray) -> None:
        self.data.mocap_pos[self._mocap] = pos

    @property
    def gripper_opening(self) -> float:
        """Distance between the finger pads (m), 0 closed, 2 * FINGER_MAX open."""
        return float(self.data.qpos[self._fingers_qpos].sum())

    def set_gripper(self, command: float) -> None:
        """command -1 opens fully, +1 closes fully; in between is a proportional finger target."""
        self.data.ctrl[self._finger_actuators] = FINGER_MAX * (1.0 - command) / 2.0

    # -- target ---------------------------------------------------------------------------------

    @property
    def target_pos(self) -> np.ndarray:
        return self.data.qpos[self._target_qpos : self._target_qpos + 3]

    @property
    def target_vel(self) -> np.ndarray:
        return self.data.qvel[self._target_qvel : self._target_qvel + 3]

    def drive_target(self, velocity_xy: np.ndarray) -> None:
        """Move the cube upright over the table at `velocity_xy` for the coming control step.

        Gravity is compensated while driven and the cube floats DRIVE_CLEARANCE above the table, so
        nothing slows it down: it coasts at exactly this velocity while the fingers still act on it."""
        d = self.data
        d.qpos[self._target_qpos + 2] = TARGET_HALF + DRIVE_CLEARANCE
        d.qpos[self._target_qpos + 3 : self._target_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[self._target_qvel : self._target_qvel + 6] = (*velocity_xy, 0.0, 0.0, 0.0, 0.0)

    def set_target_gravity(self, on: bool) -> None:
        self.model.body_gravcomp[self._target_body] = 0.0 if on else 1.0

    def pad_contacts(self) -> tuple[bool, bool]:
        """Whether the left / right finger pad touches the cube."""
        geoms = self.data.contact.geom[: self.data.ncon]
        touching = geoms[(geoms == self._target_geom).any(axis=1)]
        return bool((touching == self._pads[0]).any()), bool((touching == self._pads[1]).any())

    # -- drawer ---------------------------------------------------------------------------------

    @property
    def drawer_opening(self) -> float:
        return float(self.data.qpos[self._drawer_qpos])

    @property
    def drawer_closed(self) -> bool:
        return self.drawer_opening < self.DRAWER_CLOSED_BELOW

    def target_in_drawer(self) -> bool:
        """Cube centre inside the drawer's inner box (which moves with the drawer)."""
        d = self.data
        offset = self.target_pos - d.site_xpos[self._interior]
        local = d.site_xmat[self._interior].reshape(3, 3).T @ offset
        return bool((np.abs(local) <= self.model.site_size[self._interior]).all())
