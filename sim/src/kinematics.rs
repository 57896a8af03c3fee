//! Forward kinematics exactly as `docs/joint-angles.md` defines it.
//!
//! Segment frames (thorax, upper arm, forearm, hand) of either arm: X anterior, Y superior
//! (along the long axis, pointing proximally), Z = X x Y (the patient's right). In the
//! calibration pose every segment frame equals the body frame B.

use nalgebra::{UnitQuaternion, Vector3};

pub use telearm_body::{Joint, Segment, Side};

/// Index of each angle in [`JointAngles::deg`] ([`Joint::ALL`] order), as short names for
/// the exercise tables.
pub mod joint {
    use telearm_body::Joint;
    pub const SHOULDER_FLEXION: usize = Joint::ShoulderFlexion.index();
    pub const SHOULDER_ABDUCTION: usize = Joint::ShoulderAbduction.index();
    pub const SHOULDER_ROTATION: usize = Joint::ShoulderRotation.index();
    pub const ELBOW_FLEXION: usize = Joint::ElbowFlexion.index();
    pub const FOREARM_PRONATION: usize = Joint::ForearmPronation.index();
    pub const WRIST_FLEXION: usize = Joint::WristFlexion.index();
    pub const WRIST_DEVIATION: usize = Joint::WristDeviation.index();
}

/// The seven clinical joint angles in degrees (BRIEF.md names and signs), plus the two
/// angles the doc does not report (elbow carrying angle and wrist twist, usually 0).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointAngles {
    /// In [`Joint::ALL`] order, degrees.
    pub deg: [f64; 7],
    /// Elbow carrying (varus/valgus) angle, degrees (`Rx(carrying)` in the elbow chain).
    pub carrying_deg: f64,
    /// Residual wrist twist, degrees (`Ry(twist)` in the wrist chain).
    pub wrist_twist_deg: f64,
}

impl JointAngles {
    pub fn from_deg(deg: [f64; 7]) -> Self {
        Self {
            deg,
            carrying_deg: 0.0,
            wrist_twist_deg: 0.0,
        }
    }
}

fn rx(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a)
}
fn ry(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a)
}
fn rz(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a)
}

/// Mirror through the sagittal plane: q = (w, x, y, z) -> (w, -x, -y, z), i.e. R -> M R M
/// with M = diag(1, 1, -1) (docs/joint-angles.md, "Left arm"). Its own inverse.
pub fn mirror(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let c = q.quaternion();
    UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(c.w, -c.i, -c.j, c.k))
}

/// Joint rotations parent -> child of one arm, as the doc's forward kinematics builds them:
/// [thorax->humerus, humerus->forearm, forearm->hand], mirrored for the left arm.
pub fn joint_rotations(angles: &JointAngles, side: Side) -> [UnitQuaternion<f64>; 3] {
    use joint::*;
    let d = |i: usize| angles.deg[i].to_radians();
    // Shoulder: R = exp([(-abduction, 0, flexion)]x) * Ry(rotation).
    let swing_vec = Vector3::new(-d(SHOULDER_ABDUCTION), 0.0, d(SHOULDER_FLEXION));
    let shoulder = UnitQuaternion::from_scaled_axis(swing_vec) * ry(d(SHOULDER_ROTATION));
    // Elbow: Rz(elbow_flexion) * Rx(carrying) * Ry(forearm_pronation).
    let elbow =
        rz(d(ELBOW_FLEXION)) * rx(angles.carrying_deg.to_radians()) * ry(d(FOREARM_PRONATION));
    // Wrist: Rx(wrist_flexion) * Rz(-wrist_deviation) * Ry(twist).
    let wrist =
        rx(d(WRIST_FLEXION)) * rz(-d(WRIST_DEVIATION)) * ry(angles.wrist_twist_deg.to_radians());
    match side {
        Side::Right => [shoulder, elbow, wrist],
        Side::Left => [mirror(&shoulder), mirror(&elbow), mirror(&wrist)],
    }
}

/// World orientations of [thorax, humerus, forearm, hand] given the thorax orientation.
pub fn segment_orientations(
    q_w_thorax: &UnitQuaternion<f64>,
    angles: &JointAngles,
    side: Side,
) -> [UnitQuaternion<f64>; 4] {
    let [sh, el, wr] = joint_rotations(angles, side);
    let humerus = q_w_thorax * sh;
    let forearm = humerus * el;
    let hand = forearm * wr;
    [*q_w_thorax, humerus, forearm, hand]
}

/// Body frame B in the world for a facing direction: X_B = facing (horizontal), Y_B = up
/// (z_W), Z_B = X_B x Y_B (the patient's right). `heading_rad` is the facing direction
/// measured from east (world x) counter-clockwise (towards north).
pub fn body_frame(heading_rad: f64) -> UnitQuaternion<f64> {
    let x_b = Vector3::new(heading_rad.cos(), heading_rad.sin(), 0.0);
    let y_b = Vector3::z();
    let z_b = x_b.cross(&y_b);
    let m = nalgebra::Matrix3::from_columns(&[x_b, y_b, z_b]);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

/// Inverse of [`joint_rotations`] with the doc's decomposition (swing-twist for the
/// shoulder, Z-X'-Y'' for the elbow, X-Z'-Y'' for the wrist). The simulator uses it only
/// to check itself: `motion/` holds the agent's implementation.
pub fn decompose(rotations: &[UnitQuaternion<f64>; 3], side: Side) -> JointAngles {
    let r = match side {
        Side::Right => *rotations,
        Side::Left => [
            mirror(&rotations[0]),
            mirror(&rotations[1]),
            mirror(&rotations[2]),
        ],
    };
    let mut out = JointAngles::default();
    // Shoulder swing-twist.
    let q = r[0].quaternion();
    let (tw, ty) = if q.w >= 0.0 { (q.w, q.j) } else { (-q.w, -q.j) };
    let n = (tw * tw + ty * ty).sqrt();
    let twist = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(tw / n, 0.0, ty / n, 0.0));
    let swing = r[0] * twist.inverse();
    let s = swing.scaled_axis();
    out.deg[joint::SHOULDER_FLEXION] = s.z.to_degrees();
    out.deg[joint::SHOULDER_ABDUCTION] = -s.x.to_degrees();
    out.deg[joint::SHOULDER_ROTATION] = (2.0 * ty.atan2(tw)).to_degrees();
    // Elbow Z-X'-Y'': R = Rz(a) Rx(b) Ry(c).
    let m = r[1].to_rotation_matrix();
    let m = m.matrix();
    // Rz(a)Rx(b)Ry(c): m[(2,1)] = sin b; m[(0,1)] = -sin a cos b; m[(1,1)] = cos a cos b;
    // m[(2,0)] = -cos b sin c; m[(2,2)] = cos b cos c.
    let b = m[(2, 1)].clamp(-1.0, 1.0).asin();
    let a = (-m[(0, 1)]).atan2(m[(1, 1)]);
    let c = (-m[(2, 0)]).atan2(m[(2, 2)]);
    out.deg[joint::ELBOW_FLEXION] = a.to_degrees();
    out.carrying_deg = b.to_degrees();
    out.deg[joint::FOREARM_PRONATION] = c.to_degrees();
    // Wrist X-Z'-Y'': R = Rx(a) Rz(b) Ry(c), with b = -deviation.
    let m = r[2].to_rotation_matrix();
    let m = m.matrix();
    // Rx(a)Rz(b)Ry(c): m[(0,1)] = -sin b; m[(1,1)] = cos a cos b; m[(2,1)] = sin a cos b;
    // m[(0,0)] = cos b cos c; m[(0,2)] = cos b sin c.
    let b = (-m[(0, 1)]).clamp(-1.0, 1.0).asin();
    let a = m[(2, 1)].atan2(m[(1, 1)]);
    let c = m[(0, 2)].atan2(m[(0, 0)]);
    out.deg[joint::WRIST_FLEXION] = a.to_degrees();
    out.deg[joint::WRIST_DEVIATION] = -b.to_degrees();
    out.wrist_twist_deg = c.to_degrees();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Vector3<f64>, b: &Vector3<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    fn humerus_dir(angles: [f64; 7], side: Side) -> Vector3<f64> {
        let [sh, _, _] = joint_rotations(&JointAngles::from_deg(angles), side);
        // The humerus hangs along its own -y axis.
        sh * Vector3::new(0.0, -1.0, 0.0)
    }

    #[test]
    fn forward_flexion_90_puts_humerus_horizontal_forward() {
        let d = humerus_dir([90.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Right);
        assert!(close(&d, &Vector3::new(1.0, 0.0, 0.0), 1e-12), "{d}");
        let d = humerus_dir([90.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Left);
        assert!(close(&d, &Vector3::new(1.0, 0.0, 0.0), 1e-12), "{d}");
    }

    #[test]
    fn extension_points_humerus_backward_and_down() {
        let d = humerus_dir([-45.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Right);
        let h = 45f64.to_radians();
        assert!(
            close(&d, &Vector3::new(-h.sin(), -h.cos(), 0.0), 1e-12),
            "{d}"
        );
    }

    #[test]
    fn abduction_90_raises_each_arm_to_its_own_side() {
        // Z_B is the patient's right.
        let d = humerus_dir([0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Right);
        assert!(close(&d, &Vector3::new(0.0, 0.0, 1.0), 1e-12), "{d}");
        let d = humerus_dir([0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Left);
        assert!(close(&d, &Vector3::new(0.0, 0.0, -1.0), 1e-12), "{d}");
    }

    #[test]
    fn oblique_elevation_shares_flexion_and_abduction() {
        // Plane of elevation 45 deg, elevation 60 deg: flexion = abduction = 60 cos 45.
        let f = 60.0 * 45f64.to_radians().cos();
        let d = humerus_dir([f, f, 0.0, 0.0, 0.0, 0.0, 0.0], Side::Right);
        let e = 60f64.to_radians();
        let p = 45f64.to_radians();
        let want = Vector3::new(e.sin() * p.cos(), -e.cos(), e.sin() * p.sin());
        assert!(close(&d, &want, 1e-12), "{d} vs {want}");
    }

    fn forearm_dir(angles: [f64; 7], side: Side) -> Vector3<f64> {
        let [sh, el, _] = joint_rotations(&JointAngles::from_deg(angles), side);
        (sh * el) * Vector3::new(0.0, -1.0, 0.0)
    }

    #[test]
    fn elbow_flexion_brings_forearm_forward_and_internal_rotation_to_the_belly() {
        let d = forearm_dir([0.0, 0.0, 0.0, 90.0, 0.0, 0.0, 0.0], Side::Right);
        assert!(close(&d, &Vector3::new(1.0, 0.0, 0.0), 1e-12), "{d}");
        // Internal rotation 90 with the elbow at 90: the forearm points medially
        // (-Z for the right arm, +Z for the left).
        let d = forearm_dir([0.0, 0.0, 90.0, 90.0, 0.0, 0.0, 0.0], Side::Right);
        assert!(close(&d, &Vector3::new(0.0, 0.0, -1.0), 1e-12), "{d}");
        let d = forearm_dir([0.0, 0.0, 90.0, 90.0, 0.0, 0.0, 0.0], Side::Left);
        assert!(close(&d, &Vector3::new(0.0, 0.0, 1.0), 1e-12), "{d}");
        // Abducted 90 and elbow 90 (forearm forward): internal rotation moves it down.
        let d = forearm_dir([0.0, 90.0, 90.0, 90.0, 0.0, 0.0, 0.0], Side::Right);
        assert!(close(&d, &Vector3::new(0.0, -1.0, 0.0), 1e-12), "{d}");
    }

    #[test]
    fn pronation_turns_palm_down_with_elbow_at_90() {
        // The right palm faces medially (-Z) in the calibration pose.
        for (side, palm) in [(Side::Right, -1.0), (Side::Left, 1.0)] {
            let [sh, el, _] = joint_rotations(
                &JointAngles::from_deg([0.0, 0.0, 0.0, 90.0, 90.0, 0.0, 0.0]),
                side,
            );
            let n = (sh * el) * Vector3::new(0.0, 0.0, palm);
            assert!(
                close(&n, &Vector3::new(0.0, -1.0, 0.0), 1e-12),
                "{side:?} {n}"
            );
        }
    }

    #[test]
    fn wrist_flexion_toward_palm_and_ulnar_deviation_toward_little_finger() {
        let fingers = |a: [f64; 7]| {
            let [sh, el, wr] = joint_rotations(&JointAngles::from_deg(a), Side::Right);
            (sh * el * wr) * Vector3::new(0.0, -1.0, 0.0)
        };
        let d = fingers([0.0, 0.0, 0.0, 0.0, 0.0, 90.0, 0.0]);
        assert!(close(&d, &Vector3::new(0.0, 0.0, -1.0), 1e-12), "{d}");
        let d = fingers([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 90.0]);
        assert!(close(&d, &Vector3::new(-1.0, 0.0, 0.0), 1e-12), "{d}");
    }

    #[test]
    fn decompose_inverts_forward_kinematics() {
        let mut rng = crate::rng::SimRng::new(3, 0);
        for side in [Side::Right, Side::Left] {
            for _ in 0..200 {
                let mut a = JointAngles::from_deg([
                    rng.range(-45.0, 120.0),
                    rng.range(-30.0, 120.0),
                    rng.range(-90.0, 90.0),
                    rng.range(0.0, 140.0),
                    rng.range(-85.0, 85.0),
                    rng.range(-60.0, 60.0),
                    rng.range(-15.0, 30.0),
                ]);
                a.carrying_deg = rng.range(-10.0, 10.0);
                a.wrist_twist_deg = rng.range(-10.0, 10.0);
                let back = decompose(&joint_rotations(&a, side), side);
                for i in 0..7 {
                    assert!(
                        (back.deg[i] - a.deg[i]).abs() < 1e-9,
                        "{side:?} {i} {a:?} {back:?}"
                    );
                }
                assert!((back.carrying_deg - a.carrying_deg).abs() < 1e-9);
                assert!((back.wrist_twist_deg - a.wrist_twist_deg).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn body_frame_facing_north_has_right_pointing_east() {
        let b = body_frame(90f64.to_radians());
        assert!(close(
            &(b * Vector3::x()),
            &Vector3::new(0.0, 1.0, 0.0),
            1e-12
        ));
        assert!(close(
            &(b * Vector3::y()),
            &Vector3::new(0.0, 0.0, 1.0),
            1e-12
        ));
        assert!(close(
            &(b * Vector3::z()),
            &Vector3::new(1.0, 0.0, 0.0),
            1e-12
        ));
    }
}
