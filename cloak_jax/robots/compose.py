"""Compose an embodiment's MuJoCo model with `mujoco.MjSpec` from its description.

Steps (host side, once per `load`): build the arm (from an asset wheel), attach the
end-effector at the flange with the description's mount transform, keep only the geoms the
description asks for (visual meshes), make every geom collision-free (this library only needs
kinematics and rendering, and MJX rejects some mesh collision pairs), add the two tip sites and
the ``wrist`` camera, and a floor + light so MuJoCo's renderer shows something around the robot.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from cloak_jax import transforms as tf
from cloak_jax.robots.assets import asset_path, package_dir
from cloak_jax.robots.description import EmbodimentDesc

PANDA_XACRO = "xacro/qut_frankie_description/robots/panda_arm.xacro"
PANDA_MESHES = "meshes/FRANKA-EMIKA/Panda"
WRIST_CAMERA = "wrist"


# ----------------------------------------------------------------------------- arms


def _xacro_value(text: str) -> list[float]:
    """'${-pi/2} 0 0.333' -> floats; only arithmetic on pi is allowed in ${...}."""

    def ev(tok: str) -> float:
        m = re.fullmatch(r"\$\{([-+*/ ().\d]*pi[-+*/ ().\d]*|[-+*/ ().\d]+)\}", tok)
        if m:
            return float(eval(m.group(1), {"__builtins__": {}}, {"pi": math.pi}))  # noqa: S307
        return float(tok)

    return [ev(t) for t in text.split()]


def _panda_spec(desc: EmbodimentDesc) -> mujoco.MjSpec:
    """Franka Panda from rtb-data: joint origins/limits parsed from its panda_arm.xacro."""
    xacro = asset_path("rtbdata", PANDA_XACRO, desc.name)
    mesh_dir = asset_path("rtbdata", PANDA_MESHES, desc.name)
    root = ET.parse(xacro).getroot()
    joints = {}
    for j in root.iter("joint"):
        m = re.fullmatch(r"\$\{arm_id\}_joint(\d)", j.get("name", ""))
        if not m:
            continue
        origin = j.find("origin")
        axis = j.find("axis")
        limit = j.find("limit")
        joints[int(m.group(1))] = dict(
            type=j.get("type"),
            xyz=_xacro_value(origin.get("xyz", "0 0 0")),
            rpy=_xacro_value(origin.get("rpy", "0 0 0")),
            axis=_xacro_value(axis.get("xyz")) if axis is not None else [0.0, 0.0, 1.0],
            range=(float(limit.get("lower")), float(limit.get("upper"))) if limit is not None else None,
        )
    if sorted(joints) != list(range(1, 9)):
        raise RuntimeError(f"{xacro}: expected panda joints 1..8, found {sorted(joints)}")

    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.modelname = desc.name
    for i in range(8):
        spec.add_mesh(name=f"panda_link{i}", file=str(mesh_dir / f"link{i}.stl"))
    parent = spec.worldbody.add_body(name="panda_link0")
    parent.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="panda_link0")
    for i in range(1, 9):
        jd = joints[i]
        # URDF rpy is fixed-axis roll-pitch-yaw == our extrinsic xyz Euler.
        quat = tf.matrix_to_quat_wxyz(tf.euler_xyz_to_matrix(jd["rpy"]))
        body = parent.add_body(name=f"panda_link{i}", pos=jd["xyz"], quat=quat)
        if jd["type"] == "revolute":
            body.add_joint(
                name=f"panda_joint{i}",
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=jd["axis"],
                range=jd["range"],
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            )
        if i < 8:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"panda_link{i}")
        parent = body
    return spec


def _i2rt_spec(desc: EmbodimentDesc) -> mujoco.MjSpec:
    """An I2RT arm + gripper, composed by i2rt's own `combine_arm_and_gripper_xml`."""
    package_dir("i2rt", desc.name)  # clear error naming the extra if missing
    from i2rt.robots.utils import ArmType, GripperType, combine_arm_and_gripper_xml

    xml_path = combine_arm_and_gripper_xml(ArmType(desc.arm.model), GripperType(desc.arm.gripper_model))
    try:
        spec = mujoco.MjSpec.from_file(xml_path)
    finally:
        if xml_path.startswith("/tmp/") and os.path.exists(xml_path):
            os.remove(xml_path)
    return spec


# ----------------------------------------------------------------------------- end-effectors


def _load_ee_spec(desc: EmbodimentDesc) -> mujoco.MjSpec:
    ee = desc.end_effector
    path = asset_path(ee.package, ee.path, desc.name)
    if ee.format == "urdf":
        text = path.read_text()
        # MuJoCo's URDF importer drops visual meshes unless told otherwise.
        text, n = re.subn(
            r"(<robot\b[^>]*>)",
            r'\1<mujoco><compiler discardvisual="false" strippath="false" fusestatic="false"/></mujoco>',
            text,
            count=1,
        )
        if n != 1:
            raise ValueError(f"{path}: no <robot> element")
        spec = mujoco.MjSpec.from_string(text)
        base = path.parent
    else:
        spec = mujoco.MjSpec.from_file(str(path))
        base = path.parent / (spec.meshdir or "")
    # Mesh paths must be absolute before attaching: attaching changes the directory that
    # relative paths resolve against.
    for mesh in spec.meshes:
        if mesh.file and not os.path.isabs(mesh.file):
            mesh.file = os.path.normpath(str(base / mesh.file))
    spec.meshdir = ""
    return spec


def _is_visual(geom) -> bool:
    return geom.contype == 0 and geom.conaffinity == 0


def _subtree_bodies(body) -> list:
    out = [body]
    for child in body.bodies:
        out.extend(_subtree_bodies(child))
    return out


# ----------------------------------------------------------------------------- compose


def compose(desc: EmbodimentDesc) -> mujoco.MjSpec:
    """The embodiment's full MjSpec (not compiled)."""
    if desc.arm.builder == "panda_rtb":
        spec = _panda_spec(desc)
    elif desc.arm.builder == "i2rt":
        spec = _i2rt_spec(desc)
    else:  # pragma: no cover - validated in description.parse
        raise ValueError(desc.arm.builder)
    spec.modelname = desc.name
    flange = spec.body(desc.arm.flange_body)
    if flange is None:
        raise ValueError(f"{desc.path}: flange_body {desc.arm.flange_body!r} is not a body of the arm")

    ee = desc.end_effector
    if ee.format != "none":
        ee_spec = _load_ee_spec(desc)
        if ee.geoms == "visual":
            for g in list(ee_spec.geoms):
                if not _is_visual(g):
                    ee_spec.delete(g)
        root = ee_spec.body(ee.root_body)
        if root is None:
            raise ValueError(f"{desc.path}: end_effector.root_body {ee.root_body!r} not in {ee.path}")
        # Physics options are the arm's: copy them over so attaching does not warn of conflicts
        # in fields this library never uses.
        for key in dir(spec.option):
            if not key.startswith("_"):
                try:
                    setattr(ee_spec.option, key, getattr(spec.option, key))
                except (AttributeError, TypeError):
                    pass
        quat = tf.matrix_to_quat_wxyz(tf.euler_xyz_to_matrix(ee.mount_euler_xyz))
        frame = flange.add_frame(pos=list(ee.mount_pos), quat=list(quat))
        frame.attach_body(root, ee.prefix, "")

    # Kinematics + rendering only: no geom collides with anything.
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0

    # Sites are bookkeeping, never drawn (some wheels ship visible marker sites).
    for site in spec.sites:
        site.group = 4
    for side, tip in zip(("left", "right"), desc.tips):
        body = spec.body(tip.body)
        if body is None:
            raise ValueError(f"{desc.path}: tips.{side}.body {tip.body!r} is not a body of the model")
        body.add_site(name=f"tip_{side}", pos=list(tip.pos), size=[0.004, 0, 0], rgba=[1, 0, 0, 1], group=4)

    cam = desc.wrist_camera
    R_flange_cv = tf.euler_xyz_to_matrix(cam.euler_xyz)
    flange.add_camera(
        name=WRIST_CAMERA,
        pos=list(cam.pos),
        quat=list(tf.matrix_to_quat_wxyz(R_flange_cv @ tf.R_CV_MJ)),
        fovy=math.degrees(2 * math.atan(cam.native_size[0] / 2 / cam.fy)),
    )

    # Scene dressing for MuJoCo's renderer (not part of any mask).
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.55, 0.5, 0.45], rgb2=[0.35, 0.32, 0.3], width=512, height=512,
    )
    spec.add_material(name="floor", textures=["", "grid"], texrepeat=[8, 8])
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05], material="floor",
        contype=0, conaffinity=0,
    )
    spec.worldbody.add_light(name="key", pos=[0.5, -0.5, 2.0], dir=[-0.2, 0.2, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 1280
    return spec


def flange_subtree_geoms(model: mujoco.MjModel, flange_body: str) -> np.ndarray:
    """Ids of the visual geoms rigid beyond the flange (the flange body's subtree)."""
    flange = model.body(flange_body).id
    ids = []
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        while b != 0 and b != flange:
            b = model.body_parentid[b]
        if b == flange:
            ids.append(g)
    return np.asarray(ids, dtype=np.int32)
