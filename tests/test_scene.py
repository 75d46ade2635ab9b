"""The fixed MJCF parts come from mjx_declutter/assets/: each file names what the code looks up, every preset
compiles them as scene.py's constants say, and an edited copy of the files changes the compiled model.

MuJoCo C only: nothing here compiles JAX.
"""
import shutil
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from mjx_declutter import config, scene

# What env.py, render.py and raycount.py look up by name, per asset file.
NAMES = {
    "scene.xml": {"camera": {"scene_cam"}, "geom": {"floor"}},
    "table.xml": {"body": {"table"}, "geom": {"table_top"}},
    "arm.xml": {"body": {"robot_base", "gripper", "mocap"}, "site": {"grip"}, "weld": {"grip_weld"},
                "joint": set(scene.ARM_JOINTS) | {"left_finger", "right_finger"},
                "position": {"left_finger", "right_finger"}},
}


def _compile(cfg, assets=scene.ASSETS):
    return mujoco.MjModel.from_xml_string(scene.build_mjcf(cfg, assets))


def test_asset_files_name_what_the_code_looks_up():
    assert set(NAMES) == set(scene.PARTS) == {p.name for p in scene.ASSETS.glob("*.xml")}
    for part, wanted in NAMES.items():
        root = ET.parse(scene.ASSETS / part).getroot()  # placeholders sit in attribute values: still XML
        assert root.tag == "mujoco"
        for tag, names in wanted.items():
            assert names <= {e.get("name") for e in root.iter(tag)}, (part, tag)
    assert len(scene.ARM_JOINTS) == len(scene.ARM_QPOS_GUESS) == 7


@pytest.mark.parametrize("name", config.PRESETS)
def test_preset_compiles_the_asset_parts(name):
    cfg = config.preset(name)
    m = _compile(cfg)
    table = m.body("table")
    np.testing.assert_array_equal(table.pos, [*scene.TABLE_POS, 0])
    np.testing.assert_array_equal(m.geom("table_top").pos, [0, 0, scene.TABLE_TOP])
    np.testing.assert_array_equal(m.geom("table_top").size[:2], scene.TABLE_HALF)
    cam = m.camera("scene_cam")
    np.testing.assert_allclose(cam.pos, scene.camera_pos(), atol=5e-5)  # written with 4 decimals
    assert cam.fovy[0] == scene.CAMERA_FOVY
    np.testing.assert_array_equal(m.body("robot_base").pos, [*scene.BASE_POS, 0])
    for j in scene.ARM_JOINTS:
        assert m.joint(j).type[0] == mujoco.mjtJoint.mjJNT_HINGE
    for finger in ("left_finger", "right_finger"):
        np.testing.assert_array_equal(m.joint(finger).range, scene.FINGER_RANGE)
        np.testing.assert_array_equal(m.actuator(finger).ctrlrange, scene.FINGER_RANGE)
    # The fingertips reach FINGER_HALF_LENGTH past the grip site along the approach axis (gripper x).
    assert m.site("grip").bodyid[0] == m.body("gripper").id and not m.site("grip").pos.any()
    tip = m.body("left_finger").pos[0] + m.geom("left_finger_geom").size[0]
    assert tip == pytest.approx(scene.FINGER_HALF_LENGTH, abs=1e-12)
    # The gripper is welded to the mocap body, which starts where the task says, pointing down.
    mocap = m.body("mocap")
    assert mocap.mocapid[0] == 0 and m.nmocap == 1
    np.testing.assert_array_equal(mocap.pos, scene.GRIPPER_INIT[cfg.task])
    np.testing.assert_allclose(mocap.quat, scene.GRIP_DOWN_QUAT, atol=1e-8)
    weld = m.equality("grip_weld")
    assert weld.type[0] == mujoco.mjtEq.mjEQ_WELD
    assert (weld.obj1id[0], weld.obj2id[0]) == (mocap.id, m.body("gripper").id)
    # The object bodies come after the fixed parts, obj0 first.
    n = len(scene.slots(cfg))
    assert [m.body(m.nbody - n + i).name for i in range(n)] == [f"obj{i}" for i in range(n)]
    assert m.opt.timestep == cfg.timestep


def test_edited_asset_copy_changes_the_model(tmp_path):
    """The files are what build_mjcf reads: an edited copy changes the model, a bad placeholder fails."""
    cfg = config.preset("single")
    assets = tmp_path / "assets"
    shutil.copytree(scene.ASSETS, assets)
    path = assets / "scene.xml"
    text = path.read_text()
    assert 'fovy="${camera_fovy}"' in text
    path.write_text(text.replace('fovy="${camera_fovy}"', 'fovy="50"'))
    assert _compile(cfg, assets).camera("scene_cam").fovy[0] == 50
    assert _compile(cfg).camera("scene_cam").fovy[0] == scene.CAMERA_FOVY
    path.write_text(text.replace("${camera_fovy}", "${camera_fov}"))
    with pytest.raises(KeyError, match="camera_fov"):
        scene.build_mjcf(cfg, assets)
