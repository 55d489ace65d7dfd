//! The Panda hand's geometry: the one home of its numbers in the code (the MJCF,
//! `assets/mjcf/panda.xml`, holds the same shapes for MuJoCo). All in the hand frame `ee` (the
//! `hand` body: origin at the flange, z toward the fingers, y along finger motion), metres.
//! Clients read these through `GetServerInfo` (`HandGeometry`), not a copy.

/// The grasp point (TCP): between the finger pads, on the hand's z axis.
pub const TCP_IN_HAND_M: [f64; 3] = [0.0, 0.0, 0.1034];

/// Each finger's travel when the gripper is open (the finger joint's range is 0 to this): the
/// pads' inner faces are then this far either side of the hand's xz plane (y = +-0.04 m).
pub const FINGER_OPEN_M: f64 = 0.04;

/// z of the finger roots: the fingers' joint origin, the palm's face between them.
pub const FINGER_ROOT_Z_M: f64 = 0.0584;

/// Half extents of one finger (pad and finger body together) as a box: x (thickness),
/// y (from the pad's inner face outward), z (from the root to the tip).
pub const FINGER_HALF_M: [f64; 3] = [0.0105, 0.015, 0.0273];

/// z of the fingertips.
pub const FINGER_TIP_Z_M: f64 = FINGER_ROOT_Z_M + 2.0 * FINGER_HALF_M[2];

/// The palm (the hand body between the flange and the finger roots) as a box: half extents,
/// and its centre's z (on the hand's z axis).
pub const PALM_HALF_M: [f64; 3] = [0.03, 0.105, 0.03];
pub const PALM_CENTRE_Z_M: f64 = 0.03;

/// The wrist camera's mount: 6.5 cm to the side of the fingers (+x), 4 cm down the hand (+z),
/// tilted 15 degrees (about the hand's y axis) toward the grasp axis, so that the space
/// between the fingers is in view.
pub const CAMERA_POS_IN_HAND_M: [f64; 3] = [0.065, 0.0, 0.04];
pub const CAMERA_TILT_DEG: f64 = 15.0;

/// The centre of the open finger on side `sign` (+1: +y, -1: -y) as a box (`FINGER_HALF_M`).
pub fn open_finger_centre(sign: f64) -> [f64; 3] {
    [
        0.0,
        sign * (FINGER_OPEN_M + FINGER_HALF_M[1]),
        FINGER_ROOT_Z_M + FINGER_HALF_M[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tcp_lies_between_the_open_pads() {
        const { assert!(TCP_IN_HAND_M[2] > FINGER_ROOT_Z_M && TCP_IN_HAND_M[2] < FINGER_TIP_Z_M) };
        assert_eq!(FINGER_TIP_Z_M, 0.113);
        assert_eq!(open_finger_centre(-1.0), [0.0, -0.055, 0.0584 + 0.0273]);
    }
}
