"""The simulated KUKA LBR iiwa: SAPIEN scenes, joint drives, floor contact and the top-down camera.

Every constant of the simulation lives here, with its source. A *task* (``reaching.py``,
``pushing.py``) says which joints move, where things spawn and what is rewarded; this
module builds the scenes and reads the 32-entry numeric state out of them, for a whole
batch of instances at once. Its last section holds the geometry the task files share: the
arm's inverse kinematics (``arm_pose``), a joint tracker (``track``) and the props.

Coordinates are SAPIEN's: z is up, the robot base stands at each instance's origin.
The base is turned by -90 deg about z so that the arm's initial horizontal direction in
the pushing pose is +y, the thesis's ``alpha = 0`` axis (the spawn formulas of thesis 4.1.4).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vcrl.checkpoints import RunError
from vcrl.envs.shaders import colour_pack
from vcrl.processes import interrupts_held
from vcrl.state_layout import STATE_DIM, STATE_LAYOUT, STATE_RANGE

# --- simulation constants (thesis section 4.1) ---------------------------------------------
CONTROL_DT_S = 0.02  # thesis 4.1.1: one control step is 20 ms
PHYSICS_SUBSTEPS = 5  # ours: 4 ms physics steps keep the box contacts in pushing stable
EPISODE_STEPS = 250  # thesis 4.1.1: 250 steps, no reset on collision or success
NUM_JOINTS = 7
# Ours (the thesis's Unity value, 200, has other units): |a_i| = 1 commands 2 rad/s, so
# joint 0 turns half a circle in ~80 steps. The scripted-policy tests prove both tasks
# are solvable with it.
VELOCITY_MULTIPLIER_RAD_S = 2.0
TIP_OFFSET_M = 0.045  # the tool point: this far along link 7's z axis beyond its origin
BASE_YAW_RAD = -np.pi / 2  # turns the arm's initial direction from -x to +y (see above)

# Drives. Robot links ignore gravity, so a velocity drive tracks its target without sag;
# uncontrolled joints are held at their initial angles by a stiff position drive.
VELOCITY_DRIVE_DAMPING = 2_000.0
HOLD_DRIVE_STIFFNESS = 20_000.0
HOLD_DRIVE_DAMPING = 2_000.0
DRIVE_FORCE_LIMIT_NM = 300.0  # the URDF's effort limit
# PhysX TGS solver iterations for the robot and the box (SAPIEN's default: 10). Measured on the
# Intel Xeon development machine (2026-12): 4 doubles the steps/s of a 16-instance batch against 10,
# and both scripted controllers still solve their tasks (tests/envs/test_tasks.py).
SOLVER_POSITION_ITERATIONS = 4

# The camera's Color target: 8-bit (SAPIEN's default is FLOAT_PICTURE_FORMAT, which the benchmarks'
# legacy image path, benchmarks/legacy_image_path.py, sets through VCRL_PICTURE_FORMAT)
FLOAT_PICTURE_FORMAT = "r32g32b32a32sfloat"
PICTURE_FORMAT = os.environ.get("VCRL_PICTURE_FORMAT", "r8g8b8a8unorm")

# Camera (thesis 4.1.3): 224x224 RGB, 3 m above the base, looking straight down. The field
# of view is ours: 65 deg shows the whole reachable disc (~1.3 m) at every height.
IMAGE_SIZE = 224
CAMERA_HEIGHT_M = 3.0
CAMERA_FOV_RAD = np.deg2rad(65.0)

# The numeric observation (STATE_DIM, STATE_LAYOUT, its normalisation ranges): vcrl/state_layout.py.

# the same entries under the names of ``IiwaWorld.read``, in its order
RAW_STATE_LAYOUT = {
    "qpos": STATE_LAYOUT["joint_pos"],
    "qvel": STATE_LAYOUT["joint_vel"],
    "tip_pos": STATE_LAYOUT["ee_pos"],
    "tip_dir": STATE_LAYOUT["ee_dir"],
    "target_pos": STATE_LAYOUT["target_pos"],
    "target_dir": STATE_LAYOUT["target_dir"],
    "object_pos": STATE_LAYOUT["object_pos"],
    "object_dir": STATE_LAYOUT["object_dir"],
}

# What IiwaWorld.refresh reads per instance: qpos, qvel, then the row-major 4x4 world
# transforms of the tip link, the target and the object (zero without one).
_SENSED_QPOS, _SENSED_QVEL = slice(0, 7), slice(7, 14)
_SENSED_TIP, _SENSED_TARGET, _SENSED_OBJECT = slice(14, 30), slice(30, 46), slice(46, 62)
_SENSED_DIM = 62
_TRANSLATION, _Z_AXIS, _X_AXIS = np.array([3, 7, 11]), np.array([2, 6, 10]), np.array([0, 4, 8])
_STATE_FROM_SENSED = np.concatenate(
    [  # per state entry (STATE_LAYOUT's order), its index in the sensed row
        _SENSED_TIP.start + _TRANSLATION,
        _SENSED_TIP.start + _Z_AXIS,
        np.arange(_SENSED_QPOS.start, _SENSED_QPOS.stop),
        np.arange(_SENSED_QVEL.start, _SENSED_QVEL.stop),
        _SENSED_TARGET.start + _TRANSLATION,
        _SENSED_TARGET.start + _X_AXIS,
        _SENSED_OBJECT.start + _TRANSLATION,
        _SENSED_OBJECT.start + _X_AXIS,
    ]
)

# Instances sharing one physics scene stand this far apart (never touch, never in view).
INSTANCE_SPACING_M = 10.0
FLOOR_COLOR = [0.55, 0.55, 0.55, 1.0]

# SAPIEN compiles the camera's shaders when a render context first takes a picture (~5 s on lavapipe) and frees
# them with the context's last scene: one scene of the process's first rendering world is kept for the process's
# life, so that every later world (each evaluation, each test) finds them compiled (benchmarks/image_world_start.py).
_SHADER_KEEPER: list = []
LVP_ICD = "/usr/share/vulkan/icd.d/lvp_icd.json"
SETUP_COMMAND = "bash scripts/setup.sh"


class VulkanUnavailableError(RuntimeError):
    """SAPIEN found no Vulkan device to render with."""


class MissingAssetError(RunError, FileNotFoundError):
    """A file vcrl needs from an installed package is not there (a FileNotFoundError too, for library callers)."""


def iiwa_urdf_path() -> Path:
    """The KUKA LBR iiwa URDF shipped in the pybullet package (BSD licence)."""
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
    if not path.is_file():
        raise MissingAssetError(f"{path} is missing: reinstall pybullet ({SETUP_COMMAND})")
    return path


def configure_vulkan() -> None:
    """Use Mesa's software Vulkan driver (lavapipe) where no GPU driver is installed.

    Must run before ``import sapien``. On NVIDIA machines SAPIEN finds the NVIDIA driver
    itself, and setting the lavapipe ICD there would force the slow CPU path.
    """
    if "VK_ICD_FILENAMES" in os.environ or "VK_DRIVER_FILES" in os.environ:
        return
    icd_dir = Path("/usr/share/vulkan/icd.d")
    gpu_icds = [p for p in icd_dir.glob("*.json") if "lvp" not in p.name] if icd_dir.is_dir() else []
    gpu_icds += list(Path("/etc/vulkan/icd.d").glob("nvidia*.json")) if Path("/etc/vulkan/icd.d").is_dir() else []
    if not any("nvidia" in p.name for p in gpu_icds) and Path(LVP_ICD).is_file():
        os.environ["VK_ICD_FILENAMES"] = LVP_ICD


def import_sapien():
    """Import SAPIEN with the right Vulkan driver and the fast camera shader."""
    configure_vulkan()
    with interrupts_held():  # Ctrl-C during the extension's initialisation would be an ImportError
        import sapien

    return sapien


def _rotation_quat(matrix: np.ndarray) -> np.ndarray:
    """A unit quaternion (w, x, y, z) of a 3x3 rotation matrix."""
    sapien = import_sapien()
    t = np.eye(4)
    t[:3, :3] = matrix
    return sapien.Pose(t).q


def camera_quat() -> np.ndarray:
    """Camera orientation looking straight down; image up is world +y, image right is +x."""
    forward, up = np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])
    left = np.cross(up, forward)
    return _rotation_quat(np.stack([forward, left, up], axis=1))


@dataclass
class Instance:
    """One robot with its props, inside some scene, at a world offset."""

    scene: object
    origin: np.ndarray  # (3,) world position of the robot base
    robot: object  # PhysxArticulation
    joints: list
    tip_link: object
    link_entities: set
    target: object  # sapien.Entity, visual only
    obj: object | None  # sapien.Entity with a rigid body (pushing), or None
    camera: object | None


class IiwaWorld:
    """A batch of iiwa instances and their props, built once and reset in place.

    Numeric-only batches share one physics scene (one ``scene.step`` for all, ~1.7x faster);
    batches that render get one scene per instance, because a camera in a shared scene
    would draw every robot of the batch.
    """

    def __init__(self, task, num_envs: int, render: bool):
        sapien = import_sapien()
        self.task, self.num_envs, self.render = task, num_envs, render
        try:
            # the trimmed pack draws minimal's frames bit for bit, faster (vcrl/envs/shaders.py)
            sapien.render.set_camera_shader_dir(colour_pack(sapien))
            # 8-bit colour straight from the renderer, read back with a quarter of the bytes: lavapipe's
            # float -> unorm store rounds to nearest itself (one level off our rounding of the float
            # picture on ~1 subpixel in 20 million, tests/envs/test_render.py)
            sapien.render.set_picture_format("Color", PICTURE_FORMAT)
            with interrupts_held():  # the first scene starts the Vulkan device, in C++
                built = [_new_scene(sapien) for _ in range(num_envs if render else 1)]
        except RuntimeError as err:
            if "device" in str(err).lower() or "vulkan" in str(err).lower():
                raise VulkanUnavailableError(
                    f"SAPIEN found no Vulkan rendering device ({err}); run `{SETUP_COMMAND}` as root "
                    "to install Mesa's software Vulkan driver"
                ) from err
            raise
        scenes = [scene for scene, _ in built]
        if render and not _SHADER_KEEPER:
            _SHADER_KEEPER.append(scenes[0])
        self.scenes = scenes
        self._physx = [scene.physx_system for scene in scenes]  # looked up once: stepped 5x per control step
        robot = self._robot_builder(scenes[0])
        self.instances: list[Instance] = []
        for i in range(num_envs):
            scene = scenes[i] if render else scenes[0]
            origin = np.zeros(3) if render else np.array([INSTANCE_SPACING_M * i, 0.0, 0.0])
            self.instances.append(self._build_instance(sapien, scene, origin, robot))
        self.origins = np.stack([inst.origin for inst in self.instances])
        # contact filtering by entity id (Python wrappers are new objects on every call):
        # robot link -> its instance, minus the base, which stands on the floor by design
        self._owner_of_link = {e.global_id: k for k, inst in enumerate(self.instances) for e in inst.link_entities}
        for inst in self.instances:
            del self._owner_of_link[inst.robot.get_links()[0].entity.global_id]
        self._ground_ids = {ground.global_id for _, ground in built}
        self.controlled = np.asarray(task.controlled_joints)
        self.initial_qpos = np.deg2rad(np.asarray(task.initial_angles_deg, dtype=np.float64))
        # Bound methods and buffers for the per-step path, made once: at one instance each
        # microsecond of Python per control step counts beside PhysX's ~90 us.
        self._physx_steps = [physx.step for physx in self._physx]
        self._physx_contacts = [physx.get_contacts for physx in self._physx]
        self._velocity_setters = [
            inst.joints[j].set_drive_velocity_target for inst in self.instances for j in self.controlled
        ]
        self._getters = [
            (
                inst.robot.get_qpos,
                inst.robot.get_qvel,
                inst.tip_link.get_entity_pose,
                None if inst.obj is None else inst.obj.get_pose,
            )
            for inst in self.instances
        ]
        self._target_getters = [inst.target.get_pose for inst in self.instances]
        self._sensed = np.zeros((num_envs, _SENSED_DIM))  # what refresh() reads, before one gather into _state
        self._state = np.zeros((num_envs, STATE_DIM))  # raw state in observation order
        self._raw_views = {name: self._state[:, part] for name, part in RAW_STATE_LAYOUT.items()}
        # base-frame positions: world position minus the origin; object entries stay zero without an object
        offsets = np.zeros((num_envs, STATE_DIM))
        for name in ("tip_pos", "target_pos") + (("object_pos",) if self.instances[0].obj is not None else ()):
            offsets[:, RAW_STATE_LAYOUT[name]] = self.origins
        self._origin_offsets = offsets if offsets.any() else None  # None: every base at the world origin

    # --- building ------------------------------------------------------------------------
    def _robot_builder(self, scene):
        """The iiwa's articulation builder, parsed from its URDF once for every instance (parsing took ~55 % of a
        numeric world's build); a world that draws nothing builds its links without their visual meshes (most
        of the rest), which only a camera would see."""
        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        builder = loader.load_file_as_articulation_builder(str(iiwa_urdf_path()))
        if not self.render:
            for link in builder.link_builders:
                link.visual_records = []
        return builder

    def _build_instance(self, sapien, scene, origin: np.ndarray, builder) -> Instance:
        builder.set_scene(scene)
        robot = builder.build()
        robot.set_root_pose(sapien.Pose(origin, _rotation_quat(_yaw_matrix(BASE_YAW_RAD))))
        robot.set_solver_position_iterations(SOLVER_POSITION_ITERATIONS)
        for link in robot.get_links():
            link.disable_gravity = True
        joints = robot.get_active_joints()
        for k, joint in enumerate(joints):
            if k in self.task.controlled_joints:
                joint.set_drive_property(0.0, VELOCITY_DRIVE_DAMPING, DRIVE_FORCE_LIMIT_NM, "force")
            else:
                joint.set_drive_property(HOLD_DRIVE_STIFFNESS, HOLD_DRIVE_DAMPING, DRIVE_FORCE_LIMIT_NM, "force")
        target, obj = self.task.build_props(sapien, scene)
        if obj is not None:
            body = obj.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            body.set_solver_position_iterations(SOLVER_POSITION_ITERATIONS)
        camera = None
        if self.render:
            camera = scene.add_camera("top_down", IMAGE_SIZE, IMAGE_SIZE, CAMERA_FOV_RAD, 0.05, 10.0)
            camera.entity.set_pose(sapien.Pose(origin + [0.0, 0.0, CAMERA_HEIGHT_M], camera_quat()))
        links = {link.entity for link in robot.get_links()}
        return Instance(scene, origin, robot, joints, robot.get_links()[-1], links, target, obj, camera)

    # --- state ---------------------------------------------------------------------------
    def reset(self, target_pos: np.ndarray, object_pos: np.ndarray | None) -> None:
        """Put every robot in its initial pose and the props at the given (N, 3) positions."""
        sapien = import_sapien()
        qpos = self.initial_qpos.astype(np.float32)
        zeros = np.zeros(NUM_JOINTS, dtype=np.float32)
        for k, inst in enumerate(self.instances):
            inst.robot.set_qpos(qpos)
            inst.robot.set_qvel(zeros)
            for j, joint in enumerate(inst.joints):
                joint.set_drive_target(float(qpos[j]))
                joint.set_drive_velocity_target(0.0)
            inst.target.set_pose(sapien.Pose(inst.origin + target_pos[k]))
            if inst.obj is not None and object_pos is not None:
                # the box turns one face to the base, so the sweeping arm meets it flat
                facing = _rotation_quat(_yaw_matrix(-np.arctan2(object_pos[k, 0], object_pos[k, 1])))
                inst.obj.set_pose(sapien.Pose(inst.origin + object_pos[k], facing))
                body = inst.obj.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
                body.set_linear_velocity([0.0, 0.0, 0.0])
                body.set_angular_velocity([0.0, 0.0, 0.0])
        self._sense_targets()

    def apply_actions(self, actions: np.ndarray) -> None:
        """Set joint velocity targets from (N, 3) actions in [-1, 1]."""
        for set_velocity, action in zip(self._velocity_setters, np.ravel(actions).tolist()):
            set_velocity(action * VELOCITY_MULTIPLIER_RAD_S)  # Python floats: doubles, as numpy's float64

    def step_physics(self) -> None:
        for _ in range(PHYSICS_SUBSTEPS):
            for step in self._physx_steps:
                step()

    def read(self) -> dict[str, np.ndarray]:
        """Raw (unnormalised) state of every instance, positions relative to its base.

        Returns arrays: qpos, qvel (N, 7); tip_pos, tip_dir, target_pos, target_dir,
        object_pos, object_dir (N, 3).
        """
        self._sense_targets()  # a caller may have moved one since the reset
        return {name: view.copy() for name, view in self.refresh().items()}

    def _sense_targets(self) -> None:
        """Read the target poses into the sensed buffer: targets are visual and kinematic, so
        only ``reset`` moves them, and ``refresh`` reuses what this read."""
        for row, get_target_pose in zip(self._sensed, self._target_getters):
            row[_SENSED_TARGET] = get_target_pose().to_transformation_matrix().ravel()

    def refresh(self) -> dict[str, np.ndarray]:
        """``read``'s arrays as views into one (N, 32) buffer, refilled from the scenes.

        The next ``refresh`` overwrites them: copy what must outlive a step.
        """
        sensed = self._sensed
        for row, (get_qpos, get_qvel, get_tip_pose, get_object_pose) in zip(sensed, self._getters):
            row[_SENSED_QPOS] = get_qpos()
            row[_SENSED_QVEL] = get_qvel()
            row[_SENSED_TIP] = get_tip_pose().to_transformation_matrix().ravel()
            if get_object_pose is not None:  # else the object's entries stay zero
                row[_SENSED_OBJECT] = get_object_pose().to_transformation_matrix().ravel()
        state, raw = self._state, self._raw_views
        state[:] = sensed.take(_STATE_FROM_SENSED, axis=1)  # tip_pos holds the tip link's origin so far
        raw["tip_pos"] += TIP_OFFSET_M * raw["tip_dir"]
        if self._origin_offsets is not None:
            state -= self._origin_offsets
        return raw

    def normalised_state(self) -> np.ndarray:
        """(N, 32) float32 numeric observation of the last ``refresh`` (see ``normalise_state``)."""
        return _normalise(self._state * _STATE_SCALE, clip=True)

    def floor_contact(self) -> np.ndarray:
        """(N,) bool: a robot link touched the floor in the last physics step.

        The base link stands on the floor by design and is not counted.
        """
        touching = np.zeros(self.num_envs, dtype=bool)
        for get_contacts in self._physx_contacts:
            for contact in get_contacts():
                id0, id1 = contact.bodies[0].entity.global_id, contact.bodies[1].entity.global_id
                if id0 in self._ground_ids:
                    id0, id1 = id1, id0
                elif id1 not in self._ground_ids:
                    continue
                owner = self._owner_of_link.get(id0)
                if owner is None:
                    continue
                if any(p.separation < 1e-3 for p in contact.points):
                    touching[owner] = True
        return touching

    def render_images(self, on_drawn: Callable[[np.ndarray], None] | None = None, every: int = 0) -> np.ndarray:
        """(N, 224, 224, 3) uint8 camera frames of every instance.

        ``on_drawn(frames)``, if given, is called with each run of ``every`` instances' frames (the last run may be
        shorter) as soon as they are drawn, so that work started on them (an asynchronous backbone pass) runs while
        the next ones are drawn."""
        if not self.render:
            raise RuntimeError("this world was built without cameras (obs_mode='numeric')")
        frames = np.empty((self.num_envs, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        for scene in self.scenes:
            scene.update_render()
        every, start = every or self.num_envs, 0
        for k, inst in enumerate(self.instances):
            inst.camera.take_picture()
            rgba = inst.camera.get_picture("Color")
            # a float picture (FLOAT_PICTURE_FORMAT, the benchmarks' legacy image path): the shader clamps colours
            # to [0, 1], so x * 255 + 0.5, in float32, truncates to round(x * 255)
            frames[k] = rgba[..., :3] if rgba.dtype == np.uint8 else rgba[..., :3] * np.float32(255) + np.float32(0.5)
            if on_drawn is not None and (k + 1 - start == every or k + 1 == self.num_envs):
                on_drawn(frames[start : k + 1])
                start = k + 1
        return frames

    def close(self) -> None:
        self.instances.clear()
        self._physx.clear()
        self.scenes.clear()


def _new_scene(sapien):
    """A scene with a grey floor and soft light; returns (scene, ground entity)."""
    scene = sapien.Scene()
    scene.set_timestep(CONTROL_DT_S / PHYSICS_SUBSTEPS)
    ground = scene.add_ground(0.0, render_material=sapien.render.RenderMaterial(base_color=FLOOR_COLOR))
    scene.set_ambient_light([0.6, 0.6, 0.6])
    scene.add_directional_light([0.3, 0.2, -1.0], [0.8, 0.8, 0.8])
    return scene, ground


_STATE_ORDER = sorted(RAW_STATE_LAYOUT, key=lambda name: RAW_STATE_LAYOUT[name].start)
_STATE_SCALE = 1.0 / STATE_RANGE  # per entry, in the order of STATE_LAYOUT (thesis Table 4.1)


def project_to_pixel(points: np.ndarray) -> np.ndarray:
    """(n, 2) (row, column) pixel coordinates of (n, 3) points relative to a base."""
    focal_px = (IMAGE_SIZE / 2) / np.tan(CAMERA_FOV_RAD / 2)
    depth = CAMERA_HEIGHT_M - points[:, 2]
    centre = (IMAGE_SIZE - 1) / 2
    return np.stack([centre - focal_px * points[:, 1] / depth, centre + focal_px * points[:, 0] / depth], axis=1)


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def normalise_state(raw: dict[str, np.ndarray], clip: bool = True) -> np.ndarray:
    """(N, 32) float32 numeric observation in [-1, 1] (thesis Table 4.1).

    ``clip`` guards against a collision's velocity spike; tests check it is rarely needed.
    """
    state = np.concatenate([raw[name] for name in _STATE_ORDER], axis=1)
    state *= _STATE_SCALE
    return _normalise(state, clip)


def _normalise(scaled: np.ndarray, clip: bool) -> np.ndarray:
    """float32 of ``scaled``, clipped in place to [-1, 1] if ``clip``."""
    return (np.clip(scaled, -1.0, 1.0, out=scaled) if clip else scaled).astype(np.float32)


# --- what the task files share: the arm's reach, a joint tracker and the props ------------------
# Planar model of the arm for the scripted controllers (the URDF's link lengths): the shoulder (joint 1) above
# the base, the upper arm from it to the elbow (joint 3), the forearm from the elbow to the tool point.
SHOULDER_HEIGHT_M = 0.36
UPPER_ARM_M = 0.42
FOREARM_TO_TIP_M = 0.4 + 0.081 + TIP_OFFSET_M
ARM_POSE_JOINTS = (0, 1, 3)  # the joints ``arm_pose`` sets: base yaw, shoulder, elbow

# Pushing's props (thesis 4.1.4): a 10 cm, 0.5 kg green box on the floor and a red square (visual only)
# drawn on the floor, its actor's origin at the box centre's height.
BOX_HALF_SIZE_M = 0.05
BOX_MASS_KG = 0.5
BOX_COLOR = [0.1, 0.75, 0.15, 1.0]
SQUARE_HALF_SIZE_M = 0.05
SQUARE_COLOR = [0.85, 0.1, 0.1, 1.0]


def arm_pose(point: np.ndarray) -> np.ndarray:
    """(N, 3) angles of joints 0, 1, 3 (base yaw, shoulder, elbow; elbow up, wrist straight) that put the
    tool point at the (N, 3) ``point`` (base frame), or as close as the arm reaches toward it."""
    azimuth = np.arctan2(point[:, 0], point[:, 1])  # from +y toward +x
    dx = np.linalg.norm(point[:, :2], axis=1)
    dz = point[:, 2] - SHOULDER_HEIGHT_M
    reach = np.minimum(np.hypot(dx, dz), UPPER_ARM_M + FOREARM_TO_TIP_M - 1e-3)
    cos_a = (UPPER_ARM_M**2 + reach**2 - FOREARM_TO_TIP_M**2) / (2 * UPPER_ARM_M * reach)
    tilt_upper = np.arctan2(dx, dz) - np.arccos(np.clip(cos_a, -1.0, 1.0))  # from vertical, elbow up
    tilt_fore = np.arctan2(dx - UPPER_ARM_M * np.sin(tilt_upper), dz - UPPER_ARM_M * np.cos(tilt_upper))
    return np.stack([-azimuth, -tilt_upper, tilt_fore - tilt_upper], axis=1)


def track(raw: dict[str, np.ndarray], desired: np.ndarray, joints, gain_per_s: float = 4.0) -> np.ndarray:
    """(N, 3) velocity actions that turn ``joints`` toward the ``desired`` (N, 3) angles, proportionally."""
    error = np.angle(np.exp(1j * (desired - raw["qpos"][:, list(joints)])))
    return np.clip(gain_per_s * error / VELOCITY_MULTIPLIER_RAD_S, -1.0, 1.0)


def build_target_disk(sapien, scene, diameter_m: float, color, half_thickness_m: float, centre_z_m: float = 0.0):
    """A flat disk parallel to the floor (a thin visual cylinder turned upright), kinematic and named
    ``target``; its centre ``centre_z_m`` above (negative: below) the actor's origin, the point the
    task measures to."""
    builder = scene.create_actor_builder()
    upright = sapien.Pose([0.0, 0.0, centre_z_m], [np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0])  # cylinder axis x -> z
    builder.add_cylinder_visual(upright, radius=diameter_m / 2, half_length=half_thickness_m, material=color)
    return builder.build_kinematic(name="target")


def build_target_square(sapien, scene):
    """Pushing's red square (visual, kinematic, named ``target``), drawn on the floor below its origin,
    which stands at the box centre's height."""
    builder = scene.create_actor_builder()
    flat = [SQUARE_HALF_SIZE_M, SQUARE_HALF_SIZE_M, 0.001]
    builder.add_box_visual(sapien.Pose([0, 0, 0.0015 - BOX_HALF_SIZE_M]), half_size=flat, material=SQUARE_COLOR)
    return builder.build_kinematic(name="target")


def build_box(sapien, scene):
    """Pushing's green box (dynamic, named ``box``): 10 cm, 0.5 kg, a solid cube's inertia."""
    builder = scene.create_actor_builder()
    material = scene.create_physical_material(static_friction=0.5, dynamic_friction=0.4, restitution=0.0)
    half = [BOX_HALF_SIZE_M] * 3
    builder.add_box_collision(half_size=half, material=material)
    builder.add_box_visual(half_size=half, material=BOX_COLOR)
    builder.set_mass_and_inertia(BOX_MASS_KG, sapien.Pose(), np.full(3, BOX_MASS_KG * (2 * BOX_HALF_SIZE_M) ** 2 / 6))
    return builder.build(name="box")
