//! Per-axis PID with anti-windup and filtered derivative, and the setpoint rate limiter.

use crate::config::AxisConfig;

/// PID state of one axis (units: counts in, PWM duty out).
///
/// ```text
/// e = setpoint - position
/// D[k] = (Tf D[k-1] + kd (e[k] - e[k-1])) / (Tf + dt)   (first-order filtered derivative)
/// v = kp e + I + D + kff * setpoint_velocity
/// u = clamp(v, -max_duty, max_duty)
/// I += ki e dt, clamped to +-integrator_limit, skipped while u saturates in the
/// direction of e (conditional integration anti-windup)
/// ```
#[derive(Clone, Copy, Debug, Default)]
pub struct Pid {
    integral: f64,
    derivative: f64,
    prev_error: f64,
    primed: bool,
}

impl Pid {
    /// Forgets all state (re-arm, fault): the next output has no integral or derivative
    /// history, so nothing jumps.
    pub fn reset(&mut self) {
        *self = Pid::default();
    }

    /// The integral term, duty.
    pub fn integral(&self) -> f64 {
        self.integral
    }

    /// One update; returns the duty command.
    pub fn update(&mut self, g: &AxisConfig, error: f64, setpoint_velocity: f64, dt: f64) -> f64 {
        if self.primed {
            let tf = g.derivative_filter_s;
            self.derivative = (tf * self.derivative + g.kd * (error - self.prev_error)) / (tf + dt);
        }
        self.prev_error = error;
        self.primed = true;
        let unsat = g.kp * error + self.integral + self.derivative + g.kff * setpoint_velocity;
        let u = unsat.clamp(-g.max_duty, g.max_duty);
        let saturated_same_way = u != unsat && unsat.signum() == error.signum();
        if !saturated_same_way {
            self.integral =
                (self.integral + g.ki * error * dt).clamp(-g.integrator_limit, g.integrator_limit);
        }
        u
    }
}

/// Second-order setpoint shaping: the shaped setpoint approaches the target with
/// |velocity| <= v_max and |acceleration| <= a_max, braking in time to stop on it, so a
/// jump of the commanded target never becomes a jump of the motor. (The final step that
/// lands on the target may brake by up to 2 a_max dt, i.e. a few counts/ms.)
#[derive(Clone, Copy, Debug, Default)]
pub struct RateLimiter {
    /// Shaped position, counts.
    pub position: f64,
    /// Shaped velocity, counts/s.
    pub velocity: f64,
}

impl RateLimiter {
    /// Restarts at rest at `position` (re-seed from the measured position).
    pub fn reset(&mut self, position: f64) {
        self.position = position;
        self.velocity = 0.0;
    }

    /// Where the shaped setpoint would stop if braking now.
    pub fn stopping_point(&self, a_max: f64) -> f64 {
        self.position + self.velocity * self.velocity.abs() / (2.0 * a_max)
    }

    /// One step of `dt` towards `target`.
    pub fn step(&mut self, target: f64, v_max: f64, a_max: f64, dt: f64) {
        let d = target - self.position;
        let dv_max = a_max * dt;
        // Speed from which a discrete-time braking at a_max stops exactly at the target.
        let brake = (2.0 * a_max * d.abs() + 0.25 * dv_max * dv_max).sqrt() - 0.5 * dv_max;
        let v_des = d.signum() * brake.min(v_max);
        self.velocity += (v_des - self.velocity).clamp(-dv_max, dv_max);
        let step = self.velocity * dt;
        if d.abs() <= step.abs()
            && self.velocity.abs() <= 2.0 * dv_max
            && step.signum() == d.signum()
        {
            self.position = target;
            self.velocity = 0.0;
        } else if d == 0.0 && self.velocity.abs() <= dv_max {
            self.velocity = 0.0;
        } else {
            self.position += step;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limiter_respects_limits_and_lands_on_target() {
        let (v, a, dt) = (250_000.0, 2_500_000.0, 1e-3);
        let mut r = RateLimiter::default();
        let target = 1_000_000.0;
        let mut prev_v = 0.0;
        let mut max_pos: f64 = 0.0;
        for _ in 0..6000 {
            let p0 = r.position;
            r.step(target, v, a, dt);
            assert!((r.position - p0).abs() <= v * dt + 1e-6, "velocity bound");
            // The landing step (onto the target, at rest) may brake by up to 2 a dt.
            let landing = r.position == target && r.velocity == 0.0;
            let bound = if landing { 2.0 * a * dt } else { a * dt };
            assert!(
                (r.velocity - prev_v).abs() <= bound + 1e-6,
                "acceleration bound at {} v {} prev {}",
                r.position,
                r.velocity,
                prev_v
            );
            prev_v = r.velocity;
            max_pos = max_pos.max(r.position);
        }
        assert_eq!(r.position, target);
        assert_eq!(r.velocity, 0.0);
        assert!(max_pos <= target + 1.0, "no overshoot: {max_pos}");
        // Minimum time: 1e6 / 2.5e5 + 2.5e5 / 2.5e6 = 4.1 s; the limiter needs < 4.2 s.
        let mut r = RateLimiter::default();
        let mut n = 0;
        while r.position != target {
            r.step(target, v, a, dt);
            n += 1;
        }
        assert!(n <= 4200, "{n} cycles");
    }

    #[test]
    fn pid_anti_windup_limits_the_integral() {
        let g = AxisConfig {
            ki: 1000.0,
            integrator_limit: 100.0,
            max_duty: 50.0,
            ..crate::config::Config::default().axes[0]
        };
        let mut p = Pid::default();
        for _ in 0..1000 {
            let u = p.update(&g, 10_000.0, 0.0, 1e-3);
            assert_eq!(u, 50.0);
        }
        assert!(p.integral() <= 100.0);
        p.reset();
        assert_eq!(p.integral(), 0.0);
    }
}
