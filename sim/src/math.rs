//! The simulator's one scalar type and vector aliases.
//!
//! nalgebra (0.34) is the math library, because parry3d 0.25 — the last parry on nalgebra —
//! gives us exact shape casts for collisions with the same types; parry 0.31 moved to glam and
//! would have meant two vector libraries in one crate. `f32` throughout: parry3d's scalar, twice
//! the rays per cache line, and 1e-5 m resolution at the 100 m scale of our worlds.

/// Scalar used for every length, angle and time in the simulator.
pub type Real = f32;
/// A 3-vector (metres, m/s).
pub type Vec3 = nalgebra::Vector3<Real>;

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: Real) -> Real {
    let tau = std::f32::consts::TAU;
    let mut a = a % tau;
    if a > std::f32::consts::PI {
        a -= tau;
    } else if a <= -std::f32::consts::PI {
        a += tau;
    }
    a
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;

    #[test]
    fn wraps_into_half_open_interval() {
        use std::f32::consts::PI;
        assert_relative_eq!(wrap_angle(3.0 * PI / 2.0), -PI / 2.0, epsilon = 1e-6);
        assert_relative_eq!(wrap_angle(-3.0 * PI / 2.0), PI / 2.0, epsilon = 1e-6);
        assert_relative_eq!(wrap_angle(0.25), 0.25);
        assert!(wrap_angle(PI) > 0.0);
    }
}
