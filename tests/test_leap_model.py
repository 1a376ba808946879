"""The project's LEAP model against both references, plus its own Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from retarget.convention import JOINT_NAMES, Q_MAX, Q_MIN, real_to_sim, sim_to_real
from retarget.errors import InvalidInputError, ModelError
from retarget.leap_model import LINK_FRAMES, LeapHandModel

N_CONFIGS = 1000
TOL_M = 1e-3

# Menagerie joint name for each LEAP motor (its chain order puts flexion before the side joint).
MENAGERIE_JOINT = {
    "index_side": "if_rot", "index_flex": "if_mcp", "index_pip": "if_pip", "index_dip": "if_dip",
    "middle_side": "mf_rot", "middle_flex": "mf_mcp", "middle_pip": "mf_pip", "middle_dip": "mf_dip",
    "ring_side": "rf_rot", "ring_flex": "rf_mcp", "ring_pip": "rf_pip", "ring_dip": "rf_dip",
    "thumb_cmc": "th_cmc", "thumb_axl": "th_axl", "thumb_mcp": "th_mcp", "thumb_ip": "th_ipl",
}  # fmt: skip
URDF_TIP = {"index": "index_tip_head", "middle": "middle_tip_head", "ring": "ring_tip_head", "thumb": "thumb_tip_head"}


def random_configs(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(Q_MIN, Q_MAX, size=(n, 16))


def test_limits_match_convention(hand: LeapHandModel) -> None:
    np.testing.assert_allclose(hand.q_min, Q_MIN)
    np.testing.assert_allclose(hand.q_max, Q_MAX)


def test_link_frames_match_menagerie(hand: LeapHandModel, shared) -> None:
    mujoco = pytest.importorskip("mujoco")
    m = mujoco.MjModel.from_xml_path(str(shared / "menagerie" / "leap_hand" / "right_hand.xml"))
    d = mujoco.MjData(m)
    qadr = [m.jnt_qposadr[m.joint(MENAGERIE_JOINT[n]).id] for n in JOINT_NAMES]
    palm = m.body("palm").id
    worst = 0.0
    for q in random_configs(N_CONFIGS):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        R_w_palm, p_w_palm = d.xmat[palm].reshape(3, 3), d.xpos[palm]
        ours = hand.link_placements(q)
        for name in LINK_FRAMES:
            b = m.body(name).id
            p_palm_body = R_w_palm.T @ (d.xpos[b] - p_w_palm)
            R_palm_body = R_w_palm.T @ d.xmat[b].reshape(3, 3)
            worst = max(worst, float(np.linalg.norm(ours[name][:3, 3] - p_palm_body)))
            # Orientation: a point 5 cm out along each axis must agree too.
            worst = max(worst, 0.05 * float(np.abs(ours[name][:3, :3] - R_palm_body).max()))
    assert worst < TOL_M, f"largest link-frame disagreement with the Menagerie MJCF: {worst * 1e3:.3f} mm"


def test_fingertips_match_urdf(hand: LeapHandModel, shared) -> None:
    pin = pytest.importorskip("pinocchio")
    ref = pin.buildModelFromUrdf(str(shared / "urdf" / "leap_hand" / "leap_hand_right.urdf"))
    rd = ref.createData()
    # The URDF names its joints "0".."15" by motor index.
    ref_idx = [ref.joints[ref.getJointId(str(k))].idx_q for k in range(16)]
    palm = ref.getFrameId("palm_lower")
    tips = {f: ref.getFrameId(n) for f, n in URDF_TIP.items()}
    worst = 0.0
    for q in random_configs(N_CONFIGS, seed=1):
        qr = np.zeros(ref.nq)
        qr[ref_idx] = q
        pin.framesForwardKinematics(ref, rd, qr)
        T_palm = rd.oMf[palm]
        ours = hand.fingertips(q)
        for i, f in enumerate(("index", "middle", "ring", "thumb")):
            p_ref = T_palm.actInv(rd.oMf[tips[f]]).translation
            worst = max(worst, float(np.linalg.norm(ours[i] - p_ref)))
    assert worst < TOL_M, f"largest fingertip disagreement with the LEAP URDF: {worst * 1e3:.3f} mm"


def test_urdf_limits_are_the_reference(shared) -> None:
    pin = pytest.importorskip("pinocchio")
    ref = pin.buildModelFromUrdf(str(shared / "urdf" / "leap_hand" / "leap_hand_right.urdf"))
    idx = [ref.joints[ref.getJointId(str(k))].idx_q for k in range(16)]
    np.testing.assert_allclose(ref.lowerPositionLimit[idx], Q_MIN, atol=1e-9)
    np.testing.assert_allclose(ref.upperPositionLimit[idx], Q_MAX, atol=1e-9)


@pytest.mark.parametrize("finger", ["index", "middle", "ring", "thumb"])
def test_fingertip_jacobian_finite_difference(hand: LeapHandModel, finger: str) -> None:
    i = ("index", "middle", "ring", "thumb").index(finger)
    for q in random_configs(20, seed=2):
        J = hand.fingertip_jacobian(q, finger)
        J_fd = np.zeros((3, 16))
        h = 1e-6
        for k in range(16):
            dq = np.zeros(16)
            dq[k] = h
            J_fd[:, k] = (hand.fingertips(q + dq)[i] - hand.fingertips(q - dq)[i]) / (2 * h)
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


@pytest.mark.parametrize("finger", ["index", "thumb"])
def test_finger_chain_matches_full_model(hand: LeapHandModel, finger: str) -> None:
    chain = hand.finger_chain(finger)
    i = ("index", "middle", "ring", "thumb").index(finger)
    sl = {"index": slice(0, 4), "thumb": slice(12, 16)}[finger]
    for q in random_configs(50, seed=3):
        tj = chain.tip_and_jacobian(q[sl].copy())
        np.testing.assert_allclose(tj.x, hand.fingertips(q)[i], atol=1e-12)
        np.testing.assert_allclose(tj.J, hand.fingertip_jacobian(q, finger)[:, sl], atol=1e-12)
        np.testing.assert_allclose(chain.tip(q[sl].copy()), hand.fingertips(q)[i], atol=1e-12)


def test_real_convention_round_trip() -> None:
    q = random_configs(5)
    np.testing.assert_allclose(sim_to_real(np.zeros(16)), np.full(16, np.pi))
    np.testing.assert_allclose(real_to_sim(sim_to_real(q)), q)


def test_bad_inputs(hand: LeapHandModel, tmp_path) -> None:
    with pytest.raises(InvalidInputError, match=r"\(16,\)"):
        hand.fingertips(np.zeros(15))
    with pytest.raises(InvalidInputError, match="valid"):
        hand.fingertip_jacobian(np.zeros(16), "pinky")
    with pytest.raises(ModelError, match="not found"):
        LeapHandModel(tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x"><link name="palm"/></robot>')
    with pytest.raises(ModelError, match="16 revolute joints"):
        LeapHandModel(bad)
