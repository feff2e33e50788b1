"""The planar snake as a Pinocchio model, built programmatically from a `SnakeSpec`.

Conventions match the MuJoCo rig of `snakeop.dynamics.scene` exactly:

* Generalised coordinates ``q = [x, y, yaw, q0, ..., q14]`` (nq = nv = 3 + n_joints):
  two prismatic base joints (world x, then world y) and a revolute base joint about
  world z carry link 0; each further link k hangs from link k-1 by a revolute joint
  about z (``joint{k-1}``). Pinocchio's planar joint is deliberately not used, so that
  every coordinate is a plain 1-DoF joint like MuJoCo's ``root_x``/``root_y``/``root_yaw``.
* A link's joint frame (its "body frame") has its origin at the link's FRONT joint; the
  link extends along its -x axis; link k+1's joint sits at (-link_length, 0, 0) of link k.
* Inertia: mass ``link_mass_kg`` at (-link_length/2, 0, 0), principal inertia
  ``spec.link_inertia_kgm2`` about the CoM with the cylinder axis along link x.
* Joint armature ``actuator.joint_armature_kgm2`` on the 15 body joints (none on the
  base), which MuJoCo adds to the mass-matrix diagonal and so does Pinocchio's CRBA/RNEA.
* The model lives in the plane z = 0 (MuJoCo's rig floats at z = radius on ``root_z``;
  see `from_mujoco_state`). Gravity is Pinocchio's default (-9.81 z), which does no work
  on any planar coordinate.

MuJoCo's joint friction loss and the servos' damping are not part of M(q) or the bias
forces and are not modelled here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from snakeop.core.spec import SnakeSpec

__all__ = [
    "PinocchioFrames",
    "build_pinocchio_model",
    "base_pose_from_mujoco",
    "from_mujoco_state",
    "N_BASE_DOF",
]

N_BASE_DOF = 3  # x (m), y (m), yaw (rad)


@dataclass(frozen=True)
class PinocchioFrames:
    """Frame and joint indices of the snake model.

    Attributes:
        link: (n_links,) frame ids of the link frames (origin at each link's front joint).
        link_centre: (n_links,) frame ids at each link's centre (-link_length/2, 0, 0).
        strip: frame id of every pressure strip, by strip name (``strip{k}_{side}``), at
            (-link_length/2, ±0.9·radius, 0) of link k (left = +y).
        head_tip: frame id of the head tip, (+radius, 0, 0) of link 0.
        link_joint: (n_links,) joint ids that carry each link (link 0: the yaw base joint).
        base_joints: joint ids of root_x, root_y, root_yaw.
    """

    link: tuple[int, ...]
    link_centre: tuple[int, ...]
    strip: dict[str, int]
    head_tip: int
    link_joint: tuple[int, ...]
    base_joints: tuple[int, int, int]


def build_pinocchio_model(spec: SnakeSpec | None = None) -> tuple[pin.Model, PinocchioFrames]:
    """Build the planar snake of ``spec`` as a Pinocchio model.

    Args:
        spec: the robot (default `SnakeSpec()`).

    Returns:
        ``(model, frames)``: the `pin.Model` (nq = nv = 3 + n_joints; q as in the module
        docstring, in m and rad; joint effort limits = peak torque, N m; velocity limits =
        the drive's speed limit, rad/s; position limits ±joint_limit_rad) and its
        `PinocchioFrames`.
    """
    spec = spec or SnakeSpec()
    r, ell, m = spec.radius_m, spec.link_length_m, spec.link_mass_kg
    act = spec.actuator
    model = pin.Model()
    model.name = "snakeop_planar"
    big = np.array([1e3])

    jx = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "root_x", big, big, -big, big)
    jy = model.addJoint(jx, pin.JointModelPY(), pin.SE3.Identity(), "root_y", big, big, -big, big)
    jyaw = model.addJoint(jy, pin.JointModelRZ(), pin.SE3.Identity(), "root_yaw", big, big,
                          np.array([-1e3]), np.array([1e3]))

    inertia = pin.Inertia(m, np.array([-0.5 * ell, 0.0, 0.0]), np.diag(spec.link_inertia_kgm2))
    link_joint = [jyaw]
    parent = jyaw
    for k in range(1, spec.n_links):
        lim = spec.joint_limit_rad
        jid = model.addJoint(
            parent,
            pin.JointModelRZ(),
            pin.SE3(np.eye(3), np.array([-ell, 0.0, 0.0])),
            f"joint{k - 1}",
            np.array([act.peak_torque_nm]),
            np.array([act.speed_limit_rad_s]),
            np.array([-lim]),
            np.array([lim]),
        )
        link_joint.append(jid)
        parent = jid
    for jid in link_joint:
        model.appendBodyToJoint(jid, inertia, pin.SE3.Identity())

    armature = np.zeros(model.nv)
    armature[N_BASE_DOF:] = act.joint_armature_kgm2
    model.armature = armature
    model.damping = np.zeros(model.nv)
    model.friction = np.zeros(model.nv)

    def op_frame(name: str, jid: int, pos: tuple[float, float, float]) -> int:
        return model.addFrame(pin.Frame(name, jid, pin.SE3(np.eye(3), np.asarray(pos, float)), pin.FrameType.OP_FRAME))

    link_f, centre_f, strip_f = [], [], {}
    for k, jid in enumerate(link_joint):
        link_f.append(op_frame(f"link{k}", jid, (0.0, 0.0, 0.0)))
        centre_f.append(op_frame(f"link{k}_centre", jid, (-0.5 * ell, 0.0, 0.0)))
        if k in spec.instrumented_links:
            for side in spec.sensors.pressure_strip_sides:
                sgn = 1.0 if side == "left" else -1.0
                strip_f[f"strip{k}_{side}"] = op_frame(f"strip{k}_{side}", jid, (-0.5 * ell, sgn * 0.9 * r, 0.0))
    tip = op_frame("head_tip", jyaw, (r, 0.0, 0.0))
    frames = PinocchioFrames(
        link=tuple(link_f),
        link_centre=tuple(centre_f),
        strip=strip_f,
        head_tip=tip,
        link_joint=tuple(link_joint),
        base_joints=(jx, jy, jyaw),
    )
    return model, frames


def base_pose_from_mujoco(mjmodel) -> tuple[float, float, float]:
    """World pose (x0 m, y0 m, yaw0 rad) of the rig's link 0 at qpos = 0.

    Args:
        mjmodel: a compiled `mujoco.MjModel` of a snakeop scene (body ``link0`` is a
            child of the world body, with a pure-yaw ``body_quat``).
    """
    import mujoco

    bid = mujoco.mj_name2id(mjmodel, mujoco.mjtObj.mjOBJ_BODY, "link0")
    if bid < 0:
        raise ValueError("mjmodel has no body 'link0': not a snakeop rig")
    x0, y0 = (float(v) for v in mjmodel.body_pos[bid, :2])
    w, _, _, z = (float(v) for v in mjmodel.body_quat[bid])
    return x0, y0, 2.0 * math.atan2(z, w)


def from_mujoco_state(mjmodel, qpos: np.ndarray, qvel: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """Map the rig's MuJoCo state to this model's (q, v).

    MuJoCo's slides ``root_x``/``root_y`` are displacements along link 0's initial axes
    and ``root_z`` (index 2) is vertical; here x, y are world coordinates of link 0's
    front joint and yaw is its world heading.

    Args:
        mjmodel: the compiled rig (`mujoco.MjModel`), for link 0's initial pose.
        qpos: (4 + n_joints,) MuJoCo positions [root_x, root_y, root_z, root_yaw, q...]
            (m, rad); further entries (e.g. loose blocks) are ignored.
        qvel: (4 + n_joints,) MuJoCo velocities, or None.

    Returns:
        ``(q, v)``: (3 + n_joints,) each; v is None when qvel is None.
    """
    x0, y0, yaw0 = base_pose_from_mujoco(mjmodel)
    nj = sum(1 for j in range(mjmodel.njnt) if mjmodel.joint(j).name.startswith("joint"))
    n = 4 + nj
    qpos = np.asarray(qpos, float)
    if qpos.shape[0] < n:
        raise ValueError(f"qpos has {qpos.shape[0]} entries; the rig needs at least {n}")
    c, s = math.cos(yaw0), math.sin(yaw0)
    q = np.empty(n - 1)
    q[0] = x0 + c * qpos[0] - s * qpos[1]
    q[1] = y0 + s * qpos[0] + c * qpos[1]
    q[2] = yaw0 + qpos[3]
    q[3:] = qpos[4:n]
    if qvel is None:
        return q, None
    qvel = np.asarray(qvel, float)
    v = np.empty(n - 1)
    v[0] = c * qvel[0] - s * qvel[1]
    v[1] = s * qvel[0] + c * qvel[1]
    v[2] = qvel[3]
    v[3:] = qvel[4:n]
    return q, v
