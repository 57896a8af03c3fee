//! The seven clinical joint angles from segment orientations (docs/joint-angles.md).
//!
//! Every angle is computed from the rotation of a child segment relative to its parent
//! (thorax -> upper arm -> forearm -> hand), `R_parent,child = R_W,parent^T R_W,child`,
//! so a rotation of the whole body (trunk sway, facing direction) leaves them unchanged.
//! Decompositions (docs/joint-angles.md, "Right arm"):
//! * shoulder: swing-twist about the humerus long axis y, `R = exp([s]x) Ry(rotation)`,
//!   flexion = s_z, abduction = -s_x;
//! * elbow and forearm: Z-X'-Y'' (ISB), `R = Rz(flexion) Rx(carrying) Ry(pronation)`;
//! * wrist: X-Z'-Y'', `R = Rx(flexion) Rz(-deviation) Ry(twist)`.
//!
//! The left arm's joint rotations are mirrored through the sagittal plane first
//! (`q = (w, x, y, z) -> (w, -x, -y, z)`), so the same movement gives the same signs.
//!
//! Radians inside; the public types carry degrees (`_deg`), the clinical boundary unit.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Above this shoulder elevation (angle between the humerus and the hanging direction)
/// the swing axis approaches its singularity at 180 deg and `shoulder_rotation` is
/// ill-conditioned (docs/joint-angles.md, "Singularity"); it is still output but flagged.
pub const SHOULDER_ROTATION_RELIABLE_MAX_ELEVATION_DEG: f64 = 170.0;

pub use telearm_body::{Joint, Side, UnknownName};

/// The seven clinical joint angles in degrees, signs of BRIEF.md (positive = flexion,
/// abduction, internal rotation, elbow flexion, pronation, wrist flexion, ulnar
/// deviation), the same for both arms. All zero in the calibration pose.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointAngles {
    pub shoulder_flexion_deg: f64,
    pub shoulder_abduction_deg: f64,
    pub shoulder_rotation_deg: f64,
    pub elbow_flexion_deg: f64,
    pub forearm_pronation_deg: f64,
    pub wrist_flexion_deg: f64,
    pub wrist_deviation_deg: f64,
}

impl JointAngles {
    /// The angles in the order of [`Joint::ALL`].
    pub fn to_array(&self) -> [f64; 7] {
        [
            self.shoulder_flexion_deg,
            self.shoulder_abduction_deg,
            self.shoulder_rotation_deg,
            self.elbow_flexion_deg,
            self.forearm_pronation_deg,
            self.wrist_flexion_deg,
            self.wrist_deviation_deg,
        ]
    }

    /// Inverse of [`JointAngles::to_array`].
    pub fn from_array(a: [f64; 7]) -> Self {
        JointAngles {
            shoulder_flexion_deg: a[0],
            shoulder_abduction_deg: a[1],
            shoulder_rotation_deg: a[2],
            elbow_flexion_deg: a[3],
            forearm_pronation_deg: a[4],
            wrist_flexion_deg: a[5],
            wrist_deviation_deg: a[6],
        }
    }

    /// The angle of one joint, degrees.
    pub fn get(&self, joint: Joint) -> f64 {
        self.to_array()[joint.index()]
    }
}

/// The full arm posture: the seven reported angles plus the two secondary angles of the
/// decompositions that are not reported (elbow carrying angle, wrist twist), which make
/// the posture <-> segment-orientation map one-to-one.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ArmPose {
    pub angles: JointAngles,
    /// The X' angle of the elbow's Z-X'-Y'' sequence (varus/valgus), degrees.
    pub elbow_carrying_deg: f64,
    /// The Y'' angle of the wrist's X-Z'-Y'' sequence, degrees.
    pub wrist_twist_deg: f64,
}

impl ArmPose {
    /// A pose with the given clinical angles and zero secondary angles.
    pub fn from_angles(angles: JointAngles) -> Self {
        ArmPose {
            angles,
            elbow_carrying_deg: 0.0,
            wrist_twist_deg: 0.0,
        }
    }

    /// Shoulder elevation e: the angle between the humerus and the hanging direction,
    /// degrees. It equals the swing angle |s| = sqrt(flexion^2 + abduction^2).
    pub fn shoulder_elevation_deg(&self) -> f64 {
        self.angles
            .shoulder_flexion_deg
            .hypot(self.angles.shoulder_abduction_deg)
    }

    /// False near the swing-twist singularity (elevation above
    /// [`SHOULDER_ROTATION_RELIABLE_MAX_ELEVATION_DEG`]), where `shoulder_rotation` and the
    /// flexion/abduction split are ill-conditioned.
    pub fn shoulder_rotation_reliable(&self) -> bool {
        self.shoulder_elevation_deg() <= SHOULDER_ROTATION_RELIABLE_MAX_ELEVATION_DEG
    }
}

/// Orientations of the four anatomical segment frames in the world frame (`q_W,seg`;
/// segment frames of docs/joint-angles.md: X anterior, Y proximal along the long axis,
/// Z to the patient's right, equal to the body frame in the calibration pose).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentOrientations {
    pub thorax: UnitQuaternion<f64>,
    pub upper_arm: UnitQuaternion<f64>,
    pub forearm: UnitQuaternion<f64>,
    pub hand: UnitQuaternion<f64>,
}

/// Reflection of a rotation through the sagittal plane (M R M with M = diag(1, 1, -1)):
/// the axis n goes to det(M) M n = (-n_x, -n_y, n_z), the angle stays.
pub fn mirror_sagittal(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(q.w, -q.i, -q.j, q.k))
}

/// Joint rotation `q_parent,child = q_W,parent^-1 q_W,child`, mirrored for the left arm.
fn joint_rotation(
    parent: &UnitQuaternion<f64>,
    child: &UnitQuaternion<f64>,
    side: Side,
) -> UnitQuaternion<f64> {
    let q = parent.inverse() * child;
    match side {
        Side::Right => q,
        Side::Left => mirror_sagittal(&q),
    }
}

/// Swing-twist split of `q = q_swing q_twist` with the twist about the child's y axis and
/// the swing axis perpendicular to y. Returns (swing rotation vector, twist angle), rad.
fn swing_twist_y(q: &UnitQuaternion<f64>) -> (Vector3<f64>, f64) {
    let (w, y) = (q.w, q.j);
    let twist_norm = w.hypot(y);
    // w = y = 0 only at a swing of exactly 180 deg: the twist is undefined there; take 0.
    let twist = if twist_norm < 1e-12 {
        UnitQuaternion::identity()
    } else {
        let sign = if w < 0.0 { -1.0 } else { 1.0 };
        UnitQuaternion::new_unchecked(Quaternion::new(
            sign * w / twist_norm,
            0.0,
            sign * y / twist_norm,
            0.0,
        ))
    };
    let twist_rad = 2.0 * twist.j.atan2(twist.w);
    let mut swing = q * twist.inverse();
    if swing.w < 0.0 {
        swing = UnitQuaternion::new_unchecked(-swing.into_inner());
    }
    (rotation_vector(&swing), twist_rad)
}

/// Rotation vector (axis times angle, angle in [0, pi]) of a unit quaternion with w >= 0.
fn rotation_vector(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let v = q.imag();
    let v_norm = v.norm();
    if v_norm < 1e-12 {
        // Small-angle limit of 2 atan2(|v|, w) / |v|.
        return v * (2.0 / q.w.max(1e-12));
    }
    v * (2.0 * v_norm.atan2(q.w) / v_norm)
}

/// Z-X'-Y'' angles (a, b, c) of `R = Rz(a) Rx(b) Ry(c)`, rad.
/// From the product: R21 = sin b, R01 = -sin a cos b, R11 = cos a cos b,
/// R20 = -cos b sin c, R22 = cos b cos c.
fn euler_zxy(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let b = r[(2, 1)].clamp(-1.0, 1.0).asin();
    let a = (-r[(0, 1)]).atan2(r[(1, 1)]);
    let c = (-r[(2, 0)]).atan2(r[(2, 2)]);
    (a, b, c)
}

/// X-Z'-Y'' angles (a, b, c) of `R = Rx(a) Rz(b) Ry(c)`, rad.
/// From the product: R01 = -sin b, R21 = sin a cos b, R11 = cos a cos b,
/// R00 = cos b cos c, R02 = cos b sin c.
fn euler_xzy(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let b = (-r[(0, 1)]).clamp(-1.0, 1.0).asin();
    let a = r[(2, 1)].atan2(r[(1, 1)]);
    let c = r[(0, 2)].atan2(r[(0, 0)]);
    (a, b, c)
}

/// The arm posture (seven clinical angles plus the two secondary angles) from the four
/// segment orientations (docs/joint-angles.md).
pub fn arm_pose(segments: &SegmentOrientations, side: Side) -> ArmPose {
    let shoulder = joint_rotation(&segments.thorax, &segments.upper_arm, side);
    let (swing, rotation_rad) = swing_twist_y(&shoulder);

    let elbow = joint_rotation(&segments.upper_arm, &segments.forearm, side);
    let (elbow_flexion, carrying, pronation) = euler_zxy(elbow.to_rotation_matrix().matrix());

    let wrist = joint_rotation(&segments.forearm, &segments.hand, side);
    let (wrist_flexion, minus_deviation, wrist_twist) =
        euler_xzy(wrist.to_rotation_matrix().matrix());

    ArmPose {
        angles: JointAngles {
            shoulder_flexion_deg: swing.z.to_degrees(),
            shoulder_abduction_deg: (-swing.x).to_degrees(),
            shoulder_rotation_deg: rotation_rad.to_degrees(),
            elbow_flexion_deg: elbow_flexion.to_degrees(),
            forearm_pronation_deg: pronation.to_degrees(),
            wrist_flexion_deg: wrist_flexion.to_degrees(),
            wrist_deviation_deg: (-minus_deviation).to_degrees(),
        },
        elbow_carrying_deg: carrying.to_degrees(),
        wrist_twist_deg: wrist_twist.to_degrees(),
    }
}

/// The seven clinical joint angles from the four segment orientations.
pub fn joint_angles(segments: &SegmentOrientations, side: Side) -> JointAngles {
    arm_pose(segments, side).angles
}

fn rot(axis: Vector3<f64>, angle_deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(axis * angle_deg.to_radians())
}

/// Forward kinematics (docs/joint-angles.md, "Forward kinematics"): segment orientations
/// in the world frame from a posture and the thorax orientation `q_W,thorax`.
pub fn forward_kinematics(
    pose: &ArmPose,
    thorax: &UnitQuaternion<f64>,
    side: Side,
) -> SegmentOrientations {
    let a = &pose.angles;
    let mirror = |q: UnitQuaternion<f64>| match side {
        Side::Right => q,
        Side::Left => mirror_sagittal(&q),
    };
    let shoulder = mirror(
        UnitQuaternion::from_scaled_axis(Vector3::new(
            -a.shoulder_abduction_deg.to_radians(),
            0.0,
            a.shoulder_flexion_deg.to_radians(),
        )) * rot(Vector3::y(), a.shoulder_rotation_deg),
    );
    let elbow = mirror(
        rot(Vector3::z(), a.elbow_flexion_deg)
            * rot(Vector3::x(), pose.elbow_carrying_deg)
            * rot(Vector3::y(), a.forearm_pronation_deg),
    );
    let wrist = mirror(
        rot(Vector3::x(), a.wrist_flexion_deg)
            * rot(Vector3::z(), -a.wrist_deviation_deg)
            * rot(Vector3::y(), pose.wrist_twist_deg),
    );
    let upper_arm = thorax * shoulder;
    let forearm = upper_arm * elbow;
    let hand = forearm * wrist;
    SegmentOrientations {
        thorax: *thorax,
        upper_arm,
        forearm,
        hand,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    const TOL_DEG: f64 = 1e-9;

    /// A rotation from its columns: the child's x, y, z axes written in the parent frame
    /// (B: x forward, y up, z to the patient's right), worked out by hand per case.
    fn from_columns(x: [f64; 3], y: [f64; 3], z: [f64; 3]) -> UnitQuaternion<f64> {
        let m = Matrix3::from_columns(&[Vector3::from(x), Vector3::from(y), Vector3::from(z)]);
        assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
    }

    fn chain(
        shoulder: UnitQuaternion<f64>,
        elbow: UnitQuaternion<f64>,
        wrist: UnitQuaternion<f64>,
    ) -> SegmentOrientations {
        let thorax = UnitQuaternion::identity();
        let upper_arm = thorax * shoulder;
        let forearm = upper_arm * elbow;
        SegmentOrientations {
            thorax,
            upper_arm,
            forearm,
            hand: forearm * wrist,
        }
    }

    fn assert_angles(got: JointAngles, expected: [f64; 7], tol: f64, what: &str) {
        for (joint, (g, e)) in Joint::ALL
            .iter()
            .zip(got.to_array().iter().zip(expected.iter()))
        {
            assert!(
                (g - e).abs() < tol,
                "{what}: {joint} = {g}, expected {e} (all: {got:?})"
            );
        }
    }

    const S30: f64 = 0.5;
    const C30: f64 = 0.866_025_403_784_438_6;
    const S45: f64 = std::f64::consts::FRAC_1_SQRT_2;
    const S60: f64 = C30;
    const C60: f64 = S30;

    /// Pure planar movements from the calibration pose, each child frame written down by
    /// hand from the physical description, give the plain clinical number and sign.
    #[test]
    fn planar_movements_right_arm() {
        let id = UnitQuaternion::identity();
        // Arm forward to horizontal: distal (-y) points forward, so y = -x_B; the anterior
        // axis turns up.
        let forward_90 = from_columns([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        // Arm 45 deg backward: distal = (-s45, -s45, 0).
        let back_45 = from_columns([S45, -S45, 0.0], [S45, S45, 0.0], [0.0, 0.0, 1.0]);
        // Arm sideways (to the right) to horizontal: distal = +z_B, y = -z_B, z = x X y.
        let side_90 = from_columns([1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]);
        // Arm 30 deg across the body (to the left): distal = (0, -c30, -s30).
        let across_30 = from_columns([1.0, 0.0, 0.0], [0.0, C30, S30], [0.0, -S30, C30]);
        // Hanging humerus twisted so that its anterior axis points medially (-z_B): with
        // the elbow at 90 the hand would be at the belly (internal rotation).
        let internal_90 = from_columns([0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]);
        // Forearm twisted so that the thumb (anterior) points medially and the palm
        // (initially -z) faces backward: pronation.
        let pronated_90 = internal_90;
        // Hand bent 60 deg toward the palm (-z for the right hand): distal = (0, -c60, -s60).
        let flexed_60 = from_columns([1.0, 0.0, 0.0], [0.0, C60, S60], [0.0, -S60, C60]);
        // Hand bent 30 deg toward the little finger (posterior): distal = (-s30, -c30, 0).
        let ulnar_30 = from_columns([C30, -S30, 0.0], [S30, C30, 0.0], [0.0, 0.0, 1.0]);
        // Scaption: elevation 90 in the plane 45 deg between forward and sideways; the
        // rotation about n = (-s45, 0, s45) by 90 deg is n n^T + [n]x (Rodrigues).
        let scaption_90 = from_columns([0.5, S45, -0.5], [-S45, 0.0, -S45], [-0.5, S45, 0.5]);
        let e = 90.0 * S45;

        let cases = [
            (
                "forward 90",
                chain(forward_90, id, id),
                [90.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "back 45",
                chain(back_45, id, id),
                [-45.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "side 90",
                chain(side_90, id, id),
                [0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "across 30",
                chain(across_30, id, id),
                [0.0, -30.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "internal 90",
                chain(internal_90, id, id),
                [0.0, 0.0, 90.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "external 90",
                chain(internal_90.inverse(), id, id),
                [0.0, 0.0, -90.0, 0.0, 0.0, 0.0, 0.0],
            ),
            // Elbow flexion: the forearm relative to the humerus turns exactly like the
            // humerus in the forward raise.
            (
                "elbow 90",
                chain(id, forward_90, id),
                [0.0, 0.0, 0.0, 90.0, 0.0, 0.0, 0.0],
            ),
            (
                "pronation 90",
                chain(id, pronated_90, id),
                [0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0],
            ),
            (
                "supination 90",
                chain(id, pronated_90.inverse(), id),
                [0.0, 0.0, 0.0, 0.0, -90.0, 0.0, 0.0],
            ),
            (
                "wrist flexion 60",
                chain(id, id, flexed_60),
                [0.0, 0.0, 0.0, 0.0, 0.0, 60.0, 0.0],
            ),
            (
                "wrist extension 60",
                chain(id, id, flexed_60.inverse()),
                [0.0, 0.0, 0.0, 0.0, 0.0, -60.0, 0.0],
            ),
            (
                "ulnar 30",
                chain(id, id, ulnar_30),
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 30.0],
            ),
            (
                "radial 30",
                chain(id, id, ulnar_30.inverse()),
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -30.0],
            ),
            (
                "scaption 90",
                chain(scaption_90, id, id),
                [e, e, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
        ];
        for (what, segments, expected) in cases {
            assert_angles(
                joint_angles(&segments, Side::Right),
                expected,
                TOL_DEG,
                what,
            );
        }
    }

    /// The same movements of the left arm, written down physically for the left side
    /// (medial is +z, the palm faces +z), give the same numbers and signs.
    #[test]
    fn planar_movements_left_arm() {
        let id = UnitQuaternion::identity();
        let forward_90 = from_columns([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        // Arm sideways to the left: distal = -z_B, y = +z_B, z = x X y = -y_B.
        let side_90 = from_columns([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]);
        // 30 deg across the body (to the right): distal = (0, -c30, +s30).
        let across_30 = from_columns([1.0, 0.0, 0.0], [0.0, C30, -S30], [0.0, S30, C30]);
        // Anterior axis turned medially (+z_B): internal rotation / pronation.
        let internal_90 = from_columns([0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]);
        // Hand bent toward the palm (+z for the left hand): distal = (0, -c60, +s60).
        let flexed_60 = from_columns([1.0, 0.0, 0.0], [0.0, C60, -S60], [0.0, S60, C60]);
        // Toward the little finger (posterior, as for the right hand).
        let ulnar_30 = from_columns([C30, -S30, 0.0], [S30, C30, 0.0], [0.0, 0.0, 1.0]);

        let cases = [
            (
                "forward 90",
                chain(forward_90, id, id),
                [90.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "side 90",
                chain(side_90, id, id),
                [0.0, 90.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "across 30",
                chain(across_30, id, id),
                [0.0, -30.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "internal 90",
                chain(internal_90, id, id),
                [0.0, 0.0, 90.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "elbow 90",
                chain(id, forward_90, id),
                [0.0, 0.0, 0.0, 90.0, 0.0, 0.0, 0.0],
            ),
            (
                "pronation 90",
                chain(id, internal_90, id),
                [0.0, 0.0, 0.0, 0.0, 90.0, 0.0, 0.0],
            ),
            (
                "wrist flexion 60",
                chain(id, id, flexed_60),
                [0.0, 0.0, 0.0, 0.0, 0.0, 60.0, 0.0],
            ),
            (
                "ulnar 30",
                chain(id, id, ulnar_30),
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 30.0],
            ),
        ];
        for (what, segments, expected) in cases {
            assert_angles(joint_angles(&segments, Side::Left), expected, TOL_DEG, what);
        }
    }

    /// Goniometric test positions of docs/joint-angles.md: with the elbow at 90 deg and
    /// the arm abducted to 90, internal rotation moves the forearm (hand) downward.
    #[test]
    fn internal_rotation_in_abduction_moves_hand_down() {
        for side in [Side::Right, Side::Left] {
            let pose = ArmPose::from_angles(JointAngles {
                shoulder_abduction_deg: 90.0,
                shoulder_rotation_deg: 30.0,
                elbow_flexion_deg: 90.0,
                ..JointAngles::default()
            });
            let seg = forward_kinematics(&pose, &UnitQuaternion::identity(), side);
            let forearm_distal = seg.forearm * -Vector3::y();
            // Down by sin 30, forward by cos 30.
            assert!(
                (forearm_distal - Vector3::new(C30, -S30, 0.0)).norm() < 1e-12,
                "{side}"
            );
        }
    }

    /// Independent forward kinematics from the doc's formulas with rotation matrices
    /// (Rodrigues for the swing, elementary matrices, explicit M R M mirroring).
    fn fk_matrices(
        a: &[f64; 7],
        carrying_deg: f64,
        twist_deg: f64,
        thorax: &Matrix3<f64>,
        side: Side,
    ) -> [Matrix3<f64>; 4] {
        let rx = |d: f64| {
            let (s, c) = d.to_radians().sin_cos();
            Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
        };
        let ry = |d: f64| {
            let (s, c) = d.to_radians().sin_cos();
            Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
        };
        let rz = |d: f64| {
            let (s, c) = d.to_radians().sin_cos();
            Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
        };
        let exp = |v: Vector3<f64>| {
            let angle = v.norm();
            if angle < 1e-15 {
                return Matrix3::identity();
            }
            let n = v / angle;
            let k = Matrix3::new(0.0, -n.z, n.y, n.z, 0.0, -n.x, -n.y, n.x, 0.0);
            Matrix3::identity() + k * angle.sin() + k * k * (1.0 - angle.cos())
        };
        let m = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let mirror = |r: Matrix3<f64>| match side {
            Side::Right => r,
            Side::Left => m * r * m,
        };
        let swing = exp(Vector3::new(-a[1].to_radians(), 0.0, a[0].to_radians()));
        let shoulder = mirror(swing * ry(a[2]));
        let elbow = mirror(rz(a[3]) * rx(carrying_deg) * ry(a[4]));
        let wrist = mirror(rx(a[5]) * rz(-a[6]) * ry(twist_deg));
        let upper = thorax * shoulder;
        let fore = upper * elbow;
        [*thorax, upper, fore, fore * wrist]
    }

    use crate::test_rng::Rng;

    fn to_quat(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m))
    }

    /// Random postures over and beyond the clinical ranges, random thorax orientation
    /// (facing direction and sway), both arms: the independent forward kinematics followed
    /// by `arm_pose` returns the posture; the library's own forward kinematics agrees.
    #[test]
    fn random_round_trips_against_independent_forward_kinematics() {
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        for i in 0..2000 {
            let side = if i % 2 == 0 { Side::Right } else { Side::Left };
            // Elevation below 175 deg (the swing is unique below 180); plane of elevation
            // anywhere.
            let e = rng.uniform(0.0, 175.0);
            let p = rng.uniform(-180.0, 180.0).to_radians();
            let a = [
                e * p.cos(),
                e * p.sin(),
                rng.uniform(-179.0, 179.0),
                rng.uniform(-20.0, 170.0),
                rng.uniform(-179.0, 179.0),
                rng.uniform(-89.0, 89.0),
                rng.uniform(-60.0, 60.0),
            ];
            let carrying = rng.uniform(-40.0, 40.0);
            let twist = rng.uniform(-60.0, 60.0);
            let thorax_q = rng.rotation();
            let thorax = *thorax_q.to_rotation_matrix().matrix();
            let mats = fk_matrices(&a, carrying, twist, &thorax, side);
            let segments = SegmentOrientations {
                thorax: to_quat(&mats[0]),
                upper_arm: to_quat(&mats[1]),
                forearm: to_quat(&mats[2]),
                hand: to_quat(&mats[3]),
            };
            let pose = arm_pose(&segments, side);
            assert_angles(pose.angles, a, 1e-6, &format!("case {i} {side}"));
            assert!(
                (pose.elbow_carrying_deg - carrying).abs() < 1e-6,
                "case {i}"
            );
            assert!((pose.wrist_twist_deg - twist).abs() < 1e-6, "case {i}");
            assert!((pose.shoulder_elevation_deg() - e).abs() < 1e-6, "case {i}");

            let fk = forward_kinematics(&pose, &thorax_q, side);
            for (name, got, want) in [
                ("upper_arm", fk.upper_arm, segments.upper_arm),
                ("forearm", fk.forearm, segments.forearm),
                ("hand", fk.hand, segments.hand),
            ] {
                assert!(got.angle_to(&want) < 1e-9, "case {i}: {name}");
            }
        }
    }

    /// Rotating the whole body (facing direction, trunk sway) changes no angle.
    #[test]
    fn whole_body_rotation_changes_nothing() {
        let mut rng = Rng(42);
        let pose = ArmPose::from_angles(JointAngles::from_array([
            70.0, 20.0, -35.0, 100.0, 40.0, -20.0, 10.0,
        ]));
        let base = forward_kinematics(&pose, &UnitQuaternion::identity(), Side::Left);
        for _ in 0..100 {
            let world = rng.rotation();
            let moved = SegmentOrientations {
                thorax: world * base.thorax,
                upper_arm: world * base.upper_arm,
                forearm: world * base.forearm,
                hand: world * base.hand,
            };
            assert_angles(
                joint_angles(&moved, Side::Left),
                pose.angles.to_array(),
                1e-9,
                "world",
            );
        }
    }

    /// The two quaternion signs of each orientation are the same rotation.
    #[test]
    fn quaternion_sign_does_not_matter() {
        let pose = ArmPose::from_angles(JointAngles::from_array([
            30.0, 60.0, 120.0, 45.0, -150.0, 50.0, -25.0,
        ]));
        let seg = forward_kinematics(&pose, &UnitQuaternion::identity(), Side::Right);
        let neg = |q: UnitQuaternion<f64>| UnitQuaternion::new_unchecked(-q.into_inner());
        let flipped = SegmentOrientations {
            thorax: neg(seg.thorax),
            upper_arm: seg.upper_arm,
            forearm: neg(seg.forearm),
            hand: seg.hand,
        };
        assert_angles(
            joint_angles(&flipped, Side::Right),
            pose.angles.to_array(),
            1e-9,
            "sign",
        );
    }

    #[test]
    fn calibration_pose_is_all_zero() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 2.0);
        let seg = SegmentOrientations {
            thorax: q,
            upper_arm: q,
            forearm: q,
            hand: q,
        };
        for side in [Side::Right, Side::Left] {
            let pose = arm_pose(&seg, side);
            assert_angles(pose.angles, [0.0; 7], 1e-9, "calibration pose");
            assert!(pose.shoulder_rotation_reliable());
        }
    }

    /// Near the humerus-up singularity the rotation is flagged, below it it is not; the
    /// flexion/abduction split stays continuous up to it.
    #[test]
    fn singularity_region_is_flagged() {
        for (flexion, abduction, reliable) in [
            (169.0, 0.0, true),
            (0.0, 165.0, true),
            (171.0, 0.0, false),
            (120.0, 125.0, false),
        ] {
            let pose = ArmPose::from_angles(JointAngles {
                shoulder_flexion_deg: flexion,
                shoulder_abduction_deg: abduction,
                shoulder_rotation_deg: 20.0,
                ..JointAngles::default()
            });
            let seg = forward_kinematics(&pose, &UnitQuaternion::identity(), Side::Right);
            let got = arm_pose(&seg, Side::Right);
            assert_eq!(
                got.shoulder_rotation_reliable(),
                reliable,
                "{flexion} {abduction}"
            );
            assert!((got.angles.shoulder_flexion_deg - flexion).abs() < 1e-6);
        }
        // Exactly straight up: twist undefined, taken as 0; elevation is still 180.
        let up = SegmentOrientations {
            thorax: UnitQuaternion::identity(),
            upper_arm: rot(Vector3::z(), 180.0),
            forearm: rot(Vector3::z(), 180.0),
            hand: rot(Vector3::z(), 180.0),
        };
        let got = arm_pose(&up, Side::Right);
        assert!((got.shoulder_elevation_deg() - 180.0).abs() < 1e-9);
        assert!(!got.shoulder_rotation_reliable());
        assert!(got.angles.to_array().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn names_and_sides_parse() {
        for joint in Joint::ALL {
            assert_eq!(Joint::from_name(joint.name()), Some(joint));
        }
        assert_eq!("left".parse::<Side>(), Ok(Side::Left));
        assert_eq!("right".parse::<Side>(), Ok(Side::Right));
        assert!("Left".parse::<Side>().is_err());
    }
}
