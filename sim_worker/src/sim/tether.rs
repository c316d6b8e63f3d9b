//! The tetherball: a ball on a rope tied to the top of a pole, the rope winding
//! onto the pole as the ball circles it.
//!
//! The rope of length L is tied at height `top` on the axis of a vertical pole
//! of radius r. The ball's winding angle w (its unwrapped azimuth about the pole
//! since the start) winds |w| radians of rope onto the pole as a helix of touching
//! turns (height k = d/2π per radian for rope diameter d): the wound length is
//! s(w) = |w|√(r² + k²) and the free rope leaves the pole on its axis at height
//! c_z(w) = top − k|w| (the free rope starts on the axis, not on the pole's surface:
//! an error of at most r in the ball's horizontal position). The rope is the
//! unilateral constraint g(p) = |p − c(w(p))| + s(w(p)) ≤ L; it is integrated by
//! velocity Verlet with SHAKE/RATTLE projections (the constraint force along
//! ∇g, inelastic when the rope snaps taut). With r = 0 it is a spherical pendulum.
//! A ball of radius r_b cannot enter the pole: below the knot its centre stays
//! at least r + r_b from the axis, the horizontal radial velocity reflected with
//! restitution `pole_restitution`.

use nalgebra::Vector3;

use super::dynamics::GRAVITY;

/// Relative distance below the rope length that still counts as taut.
const TAUT_TOLERANCE: f64 = 1e-9;
/// Newton steps of the SHAKE position projection.
const PROJECTION_STEPS: usize = 8;

/// Ball position (world, pole axis at x = y = 0), velocity and winding angle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BallState {
    /// Position (m).
    pub p: Vector3<f64>,
    /// Velocity (m/s).
    pub v: Vector3<f64>,
    /// Winding angle w (rad): the ball's unwrapped azimuth about the pole since the start.
    pub winding: f64,
}

/// A rope of length `length` tied at height `top` on a pole of radius `pole_radius`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tether {
    /// Rope length L (m).
    pub length: f64,
    /// Height of the knot on the pole axis (m).
    pub top: f64,
    /// Pole radius r (m); 0 makes a spherical pendulum.
    pub pole_radius: f64,
    /// Rope diameter d (m): the helix drops d per turn.
    pub rope_diameter: f64,
    /// Ball radius r_b (m), for the collision with the pole.
    pub ball_radius: f64,
    /// Restitution of the ball on the pole.
    pub pole_restitution: f64,
    /// Gravity vector (m/s²).
    pub gravity: Vector3<f64>,
}

impl Tether {
    /// A tether under standard gravity along −z (a point ball: no pole collision
    /// until [`Tether::with_ball`]).
    pub fn new(length: f64, top: f64, pole_radius: f64, rope_diameter: f64) -> Self {
        Self {
            length,
            top,
            pole_radius,
            rope_diameter,
            ball_radius: 0.0,
            pole_restitution: 1.0,
            gravity: Vector3::new(0.0, 0.0, -GRAVITY),
        }
    }

    /// The tether with a ball of radius `radius` that bounces off the pole with
    /// restitution `restitution`.
    pub fn with_ball(self, radius: f64, restitution: f64) -> Self {
        Self {
            ball_radius: radius,
            pole_restitution: restitution,
            ..self
        }
    }

    /// Keeps a ball below the knot out of the pole (a pole of radius 0 has none).
    fn collide_with_pole(&self, s: &mut BallState) {
        let clearance = self.pole_radius + self.ball_radius;
        let rho = s.p.xy().norm();
        if self.pole_radius == 0.0 || rho >= clearance || s.p.z >= self.top || rho < 1e-12 {
            return;
        }
        let out = Vector3::new(s.p.x / rho, s.p.y / rho, 0.0);
        s.p += out * (clearance - rho);
        // Back onto the rope if the push stretched it.
        let anchor = self.anchor(s.winding);
        let free = self.free_length(s.winding);
        if (s.p - anchor).norm() > free {
            s.p = anchor + (s.p - anchor).normalize() * free;
        }
        let inward = s.v.dot(&out);
        if inward < 0.0 {
            s.v -= out * ((1.0 + self.pole_restitution) * inward);
        }
    }

    /// Helix drop per radian of winding, k = d/2π.
    fn pitch(&self) -> f64 {
        self.rope_diameter / std::f64::consts::TAU
    }

    /// Rope wound onto the pole at winding `w`: s(w) = |w|√(r² + k²).
    pub fn wound(&self, w: f64) -> f64 {
        w.abs() * self.pole_radius.hypot(self.pitch())
    }

    /// Where the free rope leaves the pole at winding `w`.
    pub fn anchor(&self, w: f64) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, self.top - self.pitch() * w.abs())
    }

    /// Free rope length L − s(w).
    pub fn free_length(&self, w: f64) -> f64 {
        self.length - self.wound(w)
    }

    /// Rope used by a ball at `p` with winding `w`: |p − c(w)| + s(w) (≤ L).
    pub fn rope_used(&self, p: &Vector3<f64>, w: f64) -> f64 {
        (p - self.anchor(w)).norm() + self.wound(w)
    }

    /// The winding after the ball moved to `p` from a state of winding `w` at `from`.
    fn wind(w: f64, from: &Vector3<f64>, p: &Vector3<f64>) -> f64 {
        let turn = from.x * p.y - from.y * p.x;
        let along = from.x * p.x + from.y * p.y;
        w + turn.atan2(along)
    }

    /// ∇g at `p` with winding `w`: the rope direction plus the winding term
    /// (∂s/∂w − u·∂c/∂w)∇w, ∇w = e_φ/ρ.
    fn gradient(&self, p: &Vector3<f64>, w: f64) -> Vector3<f64> {
        let u = (p - self.anchor(w)).normalize();
        let rho = p.xy().norm();
        if rho < 1e-9 {
            return u;
        }
        let sign = if w >= 0.0 { 1.0 } else { -1.0 };
        let dg_dw = sign * (self.pole_radius.hypot(self.pitch()) + self.pitch() * u.z);
        let e_phi = Vector3::new(-p.y / rho, p.x / rho, 0.0);
        u + e_phi * (dg_dw / rho)
    }

    /// The state of polar angle `theta` (from the downward vertical), azimuth `phi`
    /// and their rates, rope taut and unwound; the velocity that would stretch
    /// the rope (the winding's share of ∇g) is removed.
    pub fn from_spherical(&self, theta: f64, phi: f64, theta_dot: f64, phi_dot: f64) -> BallState {
        let l = self.length;
        let (st, ct) = theta.sin_cos();
        let (sp, cp) = phi.sin_cos();
        let p = self.anchor(0.0) + Vector3::new(l * st * cp, l * st * sp, -l * ct);
        let v = Vector3::new(
            l * (theta_dot * ct * cp - phi_dot * st * sp),
            l * (theta_dot * ct * sp + phi_dot * st * cp),
            l * theta_dot * st,
        );
        let n = self.gradient(&p, 0.0);
        BallState {
            p,
            v: v - n * (n.dot(&v) / n.norm_squared()),
            winding: 0.0,
        }
    }

    /// Whether the rope is taut at `s` (the ball on the constraint surface).
    pub fn taut(&self, s: &BallState) -> bool {
        self.rope_used(&s.p, s.winding) >= self.length * (1.0 - TAUT_TOLERANCE)
    }

    /// One velocity-Verlet step of `dt`: free flight under gravity, then, if the
    /// rope would stretch, the SHAKE projection back onto g = L along ∇g, and
    /// the RATTLE removal of the velocity that would stretch it.
    pub fn step(&self, s: &BallState, dt: f64) -> BallState {
        let half = s.v + self.gravity * (dt / 2.0);
        let mut p = s.p + half * dt;
        let mut w = Self::wind(s.winding, &s.p, &p);
        let mut v = half;
        if self.rope_used(&p, w) > self.length {
            let n = self.gradient(&s.p, s.winding);
            let mut kappa = 0.0;
            for _ in 0..PROJECTION_STEPS {
                let q = p + n * kappa;
                let wq = Self::wind(s.winding, &s.p, &q);
                let excess = self.rope_used(&q, wq) - self.length;
                if excess.abs() < 1e-14 {
                    break;
                }
                kappa -= excess / self.gradient(&q, wq).dot(&n);
            }
            p += n * kappa;
            w = Self::wind(s.winding, &s.p, &p);
            v += n * (kappa / dt);
        }
        v += self.gravity * (dt / 2.0);
        let next = BallState { p, v, winding: w };
        if self.taut(&next) {
            let n = self.gradient(&p, w);
            let stretch = n.dot(&v);
            if stretch > 0.0 {
                v -= n * (stretch / n.norm_squared());
            }
        }
        let mut next = BallState { v, ..next };
        self.collide_with_pole(&mut next);
        next
    }

    /// Total energy per unit mass (kinetic + potential, zero height at z = 0).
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

    /// The energy drift and the largest rope-length error of a path.
    fn drift(tether: &Tether, path: &[BallState]) -> (f64, f64) {
        let e0 = tether.energy(&path[0]);
        let energy = path
            .iter()
            .map(|s| (tether.energy(s) - e0).abs())
            .fold(0.0, f64::max);
        let rope = path
            .iter()
            .map(|s| (tether.rope_used(&s.p, s.winding) - tether.length).abs())
            .fold(0.0, f64::max);
        (energy, rope)
    }

    #[test]
    fn pendulum_conserves_energy_and_rope_length() {
        let tether = Tether::new(1.0, 1.8, 0.0, 0.0);
        let start = tether.from_spherical(0.35, 1.8, 0.1, 0.7);
        let path = tether.simulate(start, 0.002, 5000);
        let (energy, rope) = drift(&tether, &path);
        // 10 s at dt = 0.002: Verlet with RATTLE keeps energy within 1e-4 of ~27 J/kg.
        assert!(energy < 1e-4, "energy drift {energy}");
        assert!(rope < 1e-9, "rope length error {rope}");
        assert!(path.iter().all(|s| tether.taut(s)));
    }

    #[test]
    fn rope_winds_onto_the_pole_conserving_its_length_and_energy() {
        // A fast circling ball winds the rope: more than a turn in 4 s.
        let tether = Tether::new(1.0, 1.8, 0.03, 0.01);
        let start = tether.from_spherical(1.2, 0.0, 0.0, 3.5);
        let path = tether.simulate(start, 0.002, 2000);
        let end = path.last().unwrap();
        assert!(
            end.winding > std::f64::consts::TAU,
            "winding {}",
            end.winding
        );
        let wound = tether.wound(end.winding);
        assert!(wound > 0.18, "wound {wound} m");
        assert!(
            ((end.p - tether.anchor(end.winding)).norm() - (1.0 - wound)).abs() < 1e-9,
            "free rope"
        );
        let (energy, rope) = drift(&tether, &path);
        assert!(rope < 1e-9, "rope length error {rope}");
        // The rope does no work on the ball while it winds.
        assert!(
            energy < 1e-3,
            "energy drift {energy} of {}",
            tether.energy(&start)
        );
        // The winding tracks the ball's azimuth.
        let azimuth = end.p.y.atan2(end.p.x);
        let folded = (end.winding - azimuth).rem_euclid(std::f64::consts::TAU);
        assert!(folded.min(std::f64::consts::TAU - folded) < 1e-9);
    }

    #[test]
    fn the_ball_bounces_off_the_pole() {
        let tether = Tether::new(1.0, 1.8, 0.03, 0.01).with_ball(0.05, 0.5);
        // A planar swing through the pole's axis.
        let start = tether.from_spherical(0.3, 0.0, 0.0, 0.0);
        let path = tether.simulate(start, 0.002, 1000);
        let closest = path
            .iter()
            .map(|s| s.p.xy().norm())
            .fold(f64::INFINITY, f64::min);
        // (re-projecting onto the rope may leave it a few µm inside)
        assert!(closest >= 0.08 - 1e-5, "{closest}");
        // The bounce loses energy: ½(1 − e²) of the radial kinetic energy.
        let (e0, e1) = (tether.energy(&path[0]), tether.energy(&path[1000]));
        assert!(e1 < e0 - 0.1, "{e0} → {e1}");
        assert!(path
            .iter()
            .all(|s| tether.rope_used(&s.p, s.winding) <= 1.0 + 1e-9));
    }

    #[test]
    fn rope_goes_slack_in_free_flight() {
        let tether = Tether::new(1.0, 0.0, 0.0, 0.0);
        // Ball beside the knot thrown inward: the rope cannot push, so the ball
        // falls freely inside the sphere.
        let start = BallState {
            p: Vector3::new(1.0, 0.0, 0.0),
            v: Vector3::new(-2.0, 0.0, 0.0),
            winding: 0.0,
        };
        let next = tether.simulate(start, 0.002, 50);
        let t = 0.1;
        let expected = Vector3::new(1.0 - 2.0 * t, 0.0, -0.5 * GRAVITY * t * t);
        assert!((next[50].p - expected).norm() < 1e-9);
        assert!(next.iter().skip(1).all(|s| s.p.norm() < 1.0));
    }

    #[test]
    fn small_swing_has_the_textbook_period() {
        let tether = Tether::new(1.0, 0.0, 0.0, 0.0);
        let start = tether.from_spherical(0.05, 0.0, 0.0, 0.0);
        let path = tether.simulate(start, 0.002, 1500);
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
