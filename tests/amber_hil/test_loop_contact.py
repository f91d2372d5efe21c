"""The loop's contact belief (amber_hil.loop.contact) on states built from the model.

What the HIL walk over CAN needs from it (and what the in-process walk gets from the plant): the
landing seen the tick the sole reaches the ground (also a pitched sole whose heel gets there first),
the trailing foot that a touchdown impulse lifts seen leaving at once (though its measured torques
still look loaded), and no spurious touchdown of a foot rising just above the ground.
"""

import numpy as np
import pinocchio as pin

from amber_hil.config import load_robot
from amber_hil.loop.contact import ContactEstimator
from amber_hil.robot.model_terms import frame_pitch

ROBOT = load_robot()
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SIDES = ("left", "right")
LEG = {"left": slice(3, 6), "right": slice(6, 9)}


def sole_pose(q, side):
    data = ROBOT.new_data()
    pin.framesForwardKinematics(ROBOT.model, data, q)
    fid = ROBOT.sole_frame[side]
    t = data.oMf[fid].translation
    return np.array([t[0], t[2], frame_pitch(data, fid)])


def sole_jacobian(q, side):
    data = ROBOT.new_data()
    pin.computeJointJacobians(ROBOT.model, data, q)
    pin.updateFramePlacements(ROBOT.model, data)
    return pin.getFrameJacobian(ROBOT.model, data, ROBOT.sole_frame[side], LWA)[[0, 2, 4]]


def place_foot(q, side, dz, pitch):
    """q with `side`'s leg joints moved so its sole is dz above where it is now, at sole pitch `pitch`."""
    q = q.copy()
    target = sole_pose(q, side) + np.array([0.0, dz, 0.0])
    target[2] = pitch
    for _ in range(20):
        err = target - sole_pose(q, side)
        q[LEG[side]] += np.linalg.solve(sole_jacobian(q, side)[:, LEG[side]], err)
    assert np.allclose(sole_pose(q, side), target, atol=1e-12)
    return q


def leg_rates(q, side, sole_rate):
    """Joint rates of `side`'s leg that move its sole at `sole_rate` (x, z, pitch) with the base still."""
    v = np.zeros(ROBOT.nv)
    v[LEG[side]] = np.linalg.solve(sole_jacobian(q, side)[:, LEG[side]], sole_rate)
    return v


def hold_torque(q, sides=SIDES):
    """Joint torques that hold q still on `sides` (least norm): those feet look loaded."""
    data = ROBOT.new_data()
    h = pin.rnea(ROBOT.model, data, q, np.zeros(ROBOT.nv), np.zeros(ROBOT.nv))
    J = np.hstack([sole_jacobian(q, s).T for s in sides])
    x = np.linalg.lstsq(np.hstack([ROBOT.actuation, J]), h, rcond=None)[0]
    return x[:6]


def belief(est, contact, q, v, torque, ticks=1):
    est.reset(contact)
    for _ in range(ticks):
        est.update(q, v, torque, np.zeros(ROBOT.nv))
    return tuple(bool(c) for c in est.contact)


Q0 = ROBOT.squat_configuration()
TAU0 = hold_torque(Q0)
V0 = np.zeros(ROBOT.nv)


def test_standing_on_both_feet_stays_double_support():
    est = ContactEstimator(ROBOT)
    assert belief(est, (True, True), Q0, V0, TAU0, ticks=50) == (True, True)
    assert est.force[1] > 100 and est.force[4] > 100  # the hold torques load both feet


def test_the_trailing_foot_lifted_by_a_touchdown_is_seen_leaving_once_clear_of_the_floor():
    """A touchdown impulse can send the trailing sole up (~0.017 m/s on a stiff floor) while the drives
    still report stance torques for that leg: the soles moving apart give it away as soon as its
    lowest point is clear of what floor compliance explains (`separation_band_m`, 1 mm)."""
    est = ContactEstimator(ROBOT)
    for side, belief_up in (("right", (True, False)), ("left", (False, True))):
        q = place_foot(Q0, side, 1.5e-3, 0.0)
        v = leg_rates(q, side, [0.0, 0.017, 0.0])
        assert belief(est, (True, True), q, v, TAU0) == belief_up
        assert est.force[4 if side == "right" else 1] > est.on_n  # the torque estimate alone: loaded
        # 0.5 mm up is what a sole sinking into the floor makes the other one look: still down
        q = place_foot(Q0, side, 0.5e-3, 0.0)
        assert belief(est, (True, True), q, leg_rates(q, side, [0.0, 0.017, 0.0]), TAU0) == (True, True)


def test_the_landing_tick_keeps_the_trailing_foot():
    """For a while after a foot lands it is still moving down relative to the trailing sole: that is the
    landing, not the trailing foot leaving (whether the impact lifts it shows once both have settled)."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 1e-5, 0.0)
    landing = leg_rates(q, "left", [0.0, -0.023, 0.0])
    tau = hold_torque(q, ("right",))
    assert belief(est, (False, True), q, landing, tau) == (True, True)
    assert est.settle_ticks == 30  # 30 ms at 1 kHz: the landing foot sinks into the compliant floor
    for _ in range(est.settle_ticks - 1):  # still stopping
        est.update(q, landing, tau, np.zeros(ROBOT.nv))
        assert tuple(est.contact) == (True, True)
    q_up = place_foot(q, "right", 1.5e-3, 0.0)  # settled, and the trailing foot rising clear: it left
    est.update(q_up, leg_rates(q_up, "right", [0.0, 0.017, 0.0]), tau, np.zeros(ROBOT.nv))
    assert tuple(est.contact) == (True, False)
    assert ContactEstimator(ROBOT, period_s=2e-3).settle_ticks == 15  # a time, whatever the rate


def test_soles_that_barely_move_apart_stay_in_contact():
    est = ContactEstimator(ROBOT)
    v = leg_rates(Q0, "right", [0.0, 0.002, 0.0])
    assert belief(est, (True, True), Q0, v, TAU0) == (True, True)


def test_a_landing_is_seen_when_the_lowest_point_of_the_sole_reaches_the_ground():
    est = ContactEstimator(ROBOT)
    # Heel first: the sole pitched toe-up by 0.02 rad with its heel edge 0.01 mm above the ground
    # (the sole point, under the ankle, is then 1 mm up).
    heel_up = 0.0508 * np.sin(0.02)
    q = place_foot(Q0, "left", heel_up + 1e-5, -0.02)
    assert sole_pose(q, "left")[1] > 0.5e-3
    assert belief(est, (False, True), q, V0, hold_torque(q, ("right",))) == (True, True)
    # 2 mm up, flat, the right leg carrying the robot: still in the air.
    q = place_foot(Q0, "left", 2e-3, 0.0)
    assert belief(est, (False, True), q, V0, hold_torque(q, ("right",))) == (False, True)
    # ... unless the torques say the left foot is loaded (a landing the kinematics miss: ground step)
    assert belief(est, (False, True), q, V0, hold_torque(q)) == (True, True)


def test_a_foot_rising_just_above_the_ground_is_not_taken_for_a_landing():
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "right", 1e-5, 0.0)
    rising = leg_rates(q, "right", [0.0, 0.02, 0.0])
    assert belief(est, (True, False), q, rising, TAU0) == (True, False)
    still = np.zeros(ROBOT.nv)
    assert belief(est, (True, False), q, still, TAU0) == (True, True)


def test_a_foot_that_stopped_just_above_the_estimated_ground_has_landed():
    """Encoder quantisation leaves ~0.1 mm in the estimated sole height: a foot at rest 0.1 mm "up" is
    down; one still descending there is not yet, one at rest at the 2 mm hover height is not."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 1e-4, 0.0)
    tau = hold_torque(q, ("right",))
    assert belief(est, (False, True), q, V0, tau) == (True, True)
    assert belief(est, (False, True), q, leg_rates(q, "left", [0.0, -0.02, 0.0]), tau) == (False, True)
    q = place_foot(Q0, "left", 2e-3, 0.0)
    assert belief(est, (False, True), q, V0, hold_torque(q, ("right",))) == (False, True)


def test_a_lifted_foot_far_from_the_ground_is_never_a_contact_whatever_the_torques():
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 0.03, 0.0)
    assert belief(est, (True, True), q, V0, TAU0) == (False, True)


def test_a_landed_foot_rolling_flat_does_not_lift_the_trailing_foot():
    """A foot that landed on its heel rolls flat: its sole point, ahead of the heel, goes down relative
    to the trailing sole although both feet are on the ground (measured on the plant: ~0.7 rad/s for
    ~70 ms). The soles-apart rule must not take that for the trailing foot leaving."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 0.0508 * np.sin(0.03), -0.03)  # heel down, toe up
    q = place_foot(q, "right", 1.5e-3, 0.0)  # and the trailing sole as far up as a kinematic error makes it
    rolling = leg_rates(q, "left", [0.0, -0.0508 * 0.7, 0.7])  # pitching flat about the heel
    tau = hold_torque(q)
    assert belief(est, (True, True), q, rolling, tau, ticks=5) == (True, True)
    # The same relative motion without the roll is the trailing sole rising off the floor.
    sinking = leg_rates(q, "left", [0.0, -0.0508 * 0.7, 0.0])
    assert belief(est, (True, True), q, sinking, tau, ticks=5) == (True, False)


def test_the_legs_carry_the_weight_standing_and_nothing_hanging_in_the_support():
    """legs_normal_force: the joint rows of the equation of motion alone. Standing in the squat with the
    torques that hold it (a static balance with equal vertical forces), the feet carry the weight;
    hanging in the harness with the drives holding only their own legs (τ = the joint rows of h), they
    carry nothing, although the base rows would still put the weight on them (`force`)."""
    q = ROBOT.squat_configuration()
    data = ROBOT.new_data()
    v = np.zeros(ROBOT.nv)
    h = pin.nonLinearEffects(ROBOT.model, data, q, v)
    weight = ROBOT.total_mass * 9.81
    JT = np.hstack([sole_jacobian(q, s).T for s in SIDES])  # (9, 6)
    # h = B τ + Jᵀ F: the base rows fix F (with Fz split equally and no foot torque), the joint rows τ.
    base = JT[:3]
    f = np.zeros(6)
    f[1] = f[4] = weight / 2
    free = [0, 3]  # the Fx of each foot balance the base's x row (a squat needs none)
    f[free] = np.linalg.lstsq(base[:, free], h[:3] - base @ f, rcond=None)[0]
    tau = h[3:] - (JT @ f)[3:]
    est = ContactEstimator(ROBOT)
    est.update(q, v, tau, None)
    assert abs(est.legs_normal_force() - weight) < 1e-6 * weight
    est.update(q, v, h[3:].copy(), None)  # hanging: the drives hold the legs' own weight only
    assert abs(est.legs_normal_force()) < 1e-6 * weight
    assert est.force[1] + est.force[4] > 0.9 * weight  # what the base rows say meanwhile


def test_an_unloaded_foot_pitched_onto_its_toe_has_not_lifted_off():
    """Lift-off and touchdown judge the same point, the sole's lowest: a foot released by the
    controller whose ankle (sole point) is already 2.5 mm up while its toe is still on the floor is on
    the ground. Judged by the sole point it lifted, and the touchdown rule (lowest point, at rest
    within `rest_band_m`) landed it again the next tick: a step ended 0.17 s into its swing (joint
    friction case, docs/robustness.md)."""
    est = ContactEstimator(ROBOT)
    toe = 0.1524
    dz = 2.5e-3
    q = place_foot(Q0, "right", dz, np.arcsin((dz - 1e-5) / toe))  # toe down, 0.01 mm above the floor
    assert sole_pose(q, "right")[1] - sole_pose(Q0, "right")[1] > est.lift_m
    unloaded = hold_torque(q, ("left",))
    assert belief(est, (True, True), q, V0, unloaded) == (True, True)
    assert est.force[4] < est.off_n  # unloaded: only the kinematics keep it down
    # the same foot flat, its lowest point 2.5 mm up: it has left the ground
    q = place_foot(Q0, "right", dz, 0.0)
    assert belief(est, (True, True), q, V0, hold_torque(q, ("left",))) == (True, False)


def test_a_landed_sole_tipping_toe_down_over_a_ledge_does_not_lift_the_trailing_foot():
    """The -2 cm step (docs/robustness.md): the landed sole, its toe over the ledge's edge, tipped
    10.7 mrad toe-down with its toe 2.2 mm below the ground while its sole point and heel stayed on
    it. Compared with that toe, the loaded trailing foot looked 2.2 mm up and the soles-apart rule
    took it off the ground (the sequential baseline then lifted it and fell backwards, 4.13 s). The
    rule now compares with the other sole's sole point or heel."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", -0.6e-3, 0.0107)  # sole point sunk 0.6 mm, toe down
    sinking = leg_rates(q, "left", [0.0, -0.02, 0.0])  # going on down, not rolling
    tau = hold_torque(q)
    assert belief(est, (True, True), q, sinking, tau, ticks=est.settle_ticks + 5) == (True, True)
    assert est.low_height[0] < est.heel_height[0] - 1.0e-3  # the toe is the lowest point, > 1 mm down
    # A trailing foot that really rises clear of a flat front sole still leaves.
    q_up = place_foot(Q0, "right", 1.5e-3, 0.0)
    assert belief(est, (True, True), q_up, leg_rates(q_up, "right", [0.0, 0.017, 0.0]), TAU0, ticks=35) == (
        True,
        False,
    )


def right_stance_acceleration(q, torque):
    """q̈ of the model standing on the right sole alone under `torque` (v = 0): what the QP predicts
    in single support on the right, whatever holds the left foot."""
    data = ROBOT.new_data()
    M = pin.crba(ROBOT.model, data, q)
    h = pin.rnea(ROBOT.model, data, q, V0, np.zeros(ROBOT.nv))
    J = sole_jacobian(q, "right")
    kkt = np.block([[M, -J.T], [J, np.zeros((3, 3))]])
    return np.linalg.solve(kkt, np.r_[ROBOT.actuation @ torque - h, np.zeros(3)])[: ROBOT.nv]


def test_a_swing_foot_held_by_a_raised_floor_is_seen_landing_by_its_load():
    """The +1 cm step (docs/robustness.md, "Stepping up"): the swing foot lands early on the higher
    floor, well above the stance sole, and stops there carrying load. With the QP's single-support
    q̈ the equation of motion explains the torques without that foot (≈ 0 N: the estimate had
    missed the landing); the quasi-static load sees it."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 8e-3, 0.0)  # resting on a floor 8 mm above the stance sole
    tau = hold_torque(q)  # both legs carry the robot
    qdd = right_stance_acceleration(q, tau)
    est.reset((False, True))
    est.update(q, V0, tau, qdd)
    assert abs(est.force[1]) < est.off_n  # the QP's own acceleration makes the foot look free
    assert est.static_force[1] > 100.0
    assert tuple(est.contact) == (True, True)
    # Still descending at a swing foot's speed, the same load is a leg braking, not a landing.
    est.reset((False, True))
    est.update(q, leg_rates(q, "left", [0.0, -0.04, 0.0]), tau, qdd)
    assert tuple(est.contact) == (False, True)


def test_soles_on_floors_of_different_heights_stay_down_until_one_really_rises():
    """After a landing on a higher floor the landed sole stands ~8 mm above the trailing one. When the
    trailing sole then sinks into the floor (the two moving apart at 0.02 m/s), the landed foot is
    not "rising off" the other sole: its height counts from where both came down. Rising a further
    1.5 mm, it has left."""
    est = ContactEstimator(ROBOT)
    q = place_foot(Q0, "left", 8e-3, 0.0)
    tau = hold_torque(q)
    est.reset((False, True))
    est.update(q, V0, tau, None)
    assert tuple(est.contact) == (True, True)  # landed (by its load)
    sinking = leg_rates(q, "right", [0.0, -0.02, 0.0])
    for _ in range(est.landing_ticks + 10):
        est.update(q, sinking, tau, None)
        assert tuple(est.contact) == (True, True)
    q_up = place_foot(q, "left", 1.5e-3, 0.0)
    est.update(q_up, leg_rates(q_up, "left", [0.0, 0.017, 0.0]), tau, None)
    assert tuple(est.contact) == (False, True)
    # On one floor the same relative motion lifts the higher sole at once (as before the landing
    # offset): from a standing start, both soles level.
    est.reset((True, True))
    q_flat = place_foot(Q0, "left", 1.5e-3, 0.0)
    assert belief(est, (True, True), q_flat, leg_rates(q_flat, "right", [0.0, -0.02, 0.0]), TAU0) == (
        False,
        True,
    )
