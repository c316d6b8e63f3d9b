//! The tetherball: a point mass on a rope, integrated in Cartesian coordinates
//! with the rope as a unilateral constraint.

use nalgebra::Vector3;

use super::dynamics::GRAVITY;

/// Relative distance below the rope length that still counts as on the sphere.
const TAUT_TOLERANCE: f64 = 1e-6;
/// Inward radial speed (m/s) above which the rope goes slack.
const INWARD_SPEED: f64 = 1e-6;

/// Ball position and velocity relative to the pivot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallState {
    /// Position relative to the pivot (m).
    pub p: Vector3<f64>,
    /// Velocity (m/s).
    pub v: Vector3<f64>,
}

/// A rope pendulum: `a = g + λp`, `λ = −(v·v + p·g)/L²` while taut (λ ≤ 0), free
/// flight when slack; RK4 steps, then a projection back onto `|p| ≤ L`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pendulum {
    /// Rope length L (m).
    pub length: f64,
    /// Gravity vector (m/s²).
    pub gravity: Vector3<f64>,
}

impl Pendulum {
    /// A pendulum of rope length `length` under standard gravity along −z.
    pub fn new(length: f64) -> Self {
        Self {
            length,
            gravity: Vector3::new(0.0, 0.0, -GRAVITY),
        }
    }

    /// The state of polar angle `theta` (from the downward vertical), azimuth `phi`
    /// and their rates, with the rope taut.
    pub fn from_spherical(&self, theta: f64, phi: f64, theta_dot: f64, phi_dot: f64) -> BallState {
        let l = self.length;
        let (st, ct) = theta.sin_cos();
        let (sp, cp) = phi.sin_cos();
        BallState {
            p: Vector3::new(l * st * cp, l * st * sp, -l * ct),
            v: Vector3::new(
                l * (theta_dot * ct * cp - phi_dot * st * sp),
                l * (theta_dot * ct * sp + phi_dot * st * cp),
                l * theta_dot * st,
            ),
        }
    }

    /// Rope tension factor λ of a taut state (negative while the rope pulls).
    fn lambda(&self, s: &BallState) -> f64 {
        -(s.v.norm_squared() + s.p.dot(&self.gravity)) / (self.length * self.length)
    }

    /// Whether the rope is taut: the ball on the sphere, not moving inward, and
    /// the rope pulling (λ ≤ 0).
    pub fn taut(&self, s: &BallState) -> bool {
        let r = s.p.norm();
        r >= self.length * (1.0 - TAUT_TOLERANCE)
            && s.v.dot(&s.p) / r >= -INWARD_SPEED
            && self.lambda(s) <= 0.0
    }

    /// Acceleration: `g + λp` on a taut rope, `g` in free flight.
    fn acceleration(&self, s: &BallState, taut: bool) -> Vector3<f64> {
        match taut {
            true => self.gravity + s.p * self.lambda(s).min(0.0),
            false => self.gravity,
        }
    }

    /// One RK4 step of `dt` (the rope's mode fixed over the step) followed by the
    /// projection onto the sphere when the rope is, or becomes, taut.
    pub fn step(&self, s: &BallState, dt: f64) -> BallState {
        let taut = self.taut(s);
        let deriv = |x: &BallState| (x.v, self.acceleration(x, taut));
        let shift = |x: &BallState, (dp, dv): (Vector3<f64>, Vector3<f64>), h: f64| BallState {
            p: x.p + dp * h,
            v: x.v + dv * h,
        };
        let k1 = deriv(s);
        let k2 = deriv(&shift(s, k1, dt / 2.0));
        let k3 = deriv(&shift(s, k2, dt / 2.0));
        let k4 = deriv(&shift(s, k3, dt));
        let mut next = BallState {
            p: s.p + (k1.0 + (k2.0 + k3.0) * 2.0 + k4.0) * (dt / 6.0),
            v: s.v + (k1.1 + (k2.1 + k3.1) * 2.0 + k4.1) * (dt / 6.0),
        };
        let r = next.p.norm();
        if taut || r > self.length {
            let u = next.p / r;
            next.p = u * self.length;
            // A taut rope allows no radial motion; a rope snapping taut stops the
            // outward motion (inelastic).
            let radial = next.v.dot(&u);
            if taut || radial > 0.0 {
                next.v -= u * radial;
            }
        }
        next
    }

    /// Total energy per unit mass (kinetic + potential, pivot at zero height).
    pub fn energy(&self, s: &BallState) -> f64 {
        0.5 * s.v.norm_squared() - self.gravity.dot(&s.p)
    }

    /// `steps + 1` states: the start and each step of `dt`.
    pub fn simulate(&self, start: BallState, dt: f64, steps: usize) -> Vec<BallState> {
        let mut out = Vec::with_capacity(steps + 1);
        let mut s = start;
        out.push(s);
        for _ in 0..steps {
            s = self.step(&s, dt);
            out.push(s);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taut_pendulum_conserves_energy_and_rope_length() {
        let pendulum = Pendulum::new(1.0);
        let start = pendulum.from_spherical(0.35, 1.8, 0.1, 0.7);
        let path = pendulum.simulate(start, 0.002, 5000);
        let e0 = pendulum.energy(&start);
        let drift = path
            .iter()
            .map(|s| (pendulum.energy(s) - e0).abs())
            .fold(0.0, f64::max);
        // 10 s at dt = 0.002: RK4 plus projection loses < 1e-6 J/kg (of ~9.3).
        assert!(drift < 1e-6, "energy drift {drift}");
        for s in &path {
            assert!(
                (s.p.norm() - 1.0).abs() < 1e-9,
                "rope length {}",
                s.p.norm()
            );
            // Velocity stays tangential.
            assert!(s.v.dot(&s.p).abs() < 1e-6);
        }
    }

    #[test]
    fn rope_goes_slack_in_free_flight() {
        let pendulum = Pendulum::new(1.0);
        // Ball beside the pivot thrown inward: the rope cannot push, so the ball
        // falls freely inside the sphere.
        let start = BallState {
            p: Vector3::new(1.0, 0.0, 0.0),
            v: Vector3::new(-2.0, 0.0, 0.0),
        };
        let next = pendulum.simulate(start, 0.002, 50);
        let t = 0.1;
        let expected = Vector3::new(1.0 - 2.0 * t, 0.0, -0.5 * GRAVITY * t * t);
        assert!((next[50].p - expected).norm() < 1e-9);
        assert!(next.iter().skip(1).all(|s| s.p.norm() < 1.0));
    }

    #[test]
    fn small_swing_has_the_textbook_period() {
        let pendulum = Pendulum::new(1.0);
        let start = pendulum.from_spherical(0.05, 0.0, 0.0, 0.0);
        let path = pendulum.simulate(start, 0.002, 1500);
        // First return to x > 0 maximum: T = 2π√(L/g)(1 + θ²/16).
        let period =
            2.0 * std::f64::consts::PI * (1.0 / GRAVITY).sqrt() * (1.0 + 0.05f64.powi(2) / 16.0);
        let k = (600..1500)
            .max_by(|&a, &b| path[a].p.x.total_cmp(&path[b].p.x))
            .unwrap();
        assert!(
            (k as f64 * 0.002 - period).abs() < 0.003,
            "{}",
            k as f64 * 0.002
        );
    }
}
