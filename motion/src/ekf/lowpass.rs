//! The two low-pass filters the rest detector and the accelerometer update use, on
//! three axes at once.

use super::*;

/// First-order low-pass with a time constant, tolerant of irregular steps.
#[derive(Debug, Clone, Copy)]
pub(super) struct LowPass3 {
    pub(super) value: Vector3<f64>,
    initialised: bool,
}

impl LowPass3 {
    #[inline]
    pub(super) fn new() -> Self {
        LowPass3 {
            value: Vector3::zeros(),
            initialised: false,
        }
    }
    #[inline]
    pub(super) fn update(&mut self, x: &Vector3<f64>, dt: f64, tau: f64) -> Vector3<f64> {
        if !self.initialised {
            self.value = *x;
            self.initialised = true;
        } else {
            let alpha = dt / (tau + dt);
            self.value += alpha * (x - self.value);
        }
        self.value
    }
}

/// Second-order Butterworth low-pass, three channels, direct form II transposed.
/// Bilinear transform with pre-warping; cut-off `fc = sqrt(2) / (2 pi tau)` so that `tau`
/// is the time constant of the non-oscillating part of the step response (the
/// parametrisation of VQF, Laidig & Seel 2023, eq. 12).
#[derive(Debug, Clone, Copy)]
pub(super) struct Butterworth3 {
    b: [f64; 3],
    a: [f64; 2],
    state: [[f64; 2]; 3],
    coeff_dt_s: f64,
    coeff_tau_s: f64,
    last: Vector3<f64>,
    initialised: bool,
}

impl Butterworth3 {
    #[inline]
    pub(super) fn new() -> Self {
        Butterworth3 {
            b: [0.0; 3],
            a: [0.0; 2],
            state: [[0.0; 2]; 3],
            coeff_dt_s: 0.0,
            coeff_tau_s: 0.0,
            last: Vector3::zeros(),
            initialised: false,
        }
    }

    #[inline]
    pub(super) fn set_coefficients(&mut self, dt: f64, tau: f64) {
        let fc = std::f64::consts::SQRT_2 / (2.0 * std::f64::consts::PI * tau);
        let c = (std::f64::consts::PI * fc * dt).tan();
        let d = c * c + std::f64::consts::SQRT_2 * c + 1.0;
        let b0 = c * c / d;
        self.b = [b0, 2.0 * b0, b0];
        self.a = [
            2.0 * (c * c - 1.0) / d,
            (1.0 - std::f64::consts::SQRT_2 * c + c * c) / d,
        ];
        self.coeff_dt_s = dt;
        self.coeff_tau_s = tau;
    }

    /// Steady state at `x` (output = input = x).
    #[inline]
    pub(super) fn reset(&mut self, x: &Vector3<f64>) {
        for i in 0..3 {
            self.state[i] = [x[i] * (1.0 - self.b[0]), x[i] * (self.b[2] - self.a[1])];
        }
        self.last = *x;
        self.initialised = true;
    }

    #[inline]
    pub(super) fn update(&mut self, x: &Vector3<f64>, dt: f64, tau: f64) -> Vector3<f64> {
        if tau <= 0.0 || dt <= 0.0 {
            self.last = *x;
            return *x;
        }
        // Recompute for a new (nominal) step; the state is re-seated at the last output
        // so the output stays continuous.
        if (dt - self.coeff_dt_s).abs() > 0.05 * self.coeff_dt_s || tau != self.coeff_tau_s {
            self.set_coefficients(dt, tau);
            if self.initialised {
                let last = self.last;
                self.reset(&last);
            }
        }
        if !self.initialised {
            self.reset(x);
            return *x;
        }
        let mut y = Vector3::zeros();
        for i in 0..3 {
            let yi = self.b[0] * x[i] + self.state[i][0];
            self.state[i][0] = self.b[1] * x[i] - self.a[0] * yi + self.state[i][1];
            self.state[i][1] = self.b[2] * x[i] - self.a[1] * yi;
            y[i] = yi;
        }
        self.last = y;
        y
    }
}
