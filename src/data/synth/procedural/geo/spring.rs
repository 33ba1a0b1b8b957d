//! Helical springs lying on their side.

use std::f32::consts::TAU;

use super::{len, normalize, Surf};
use crate::data::synth::parts::sd_box;

/// A helical spring lying on its side, axis along `u`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Spring {
    /// Half length of the coil body.
    pub hl: f32,
    /// Coil radius to the wire's centre, and the wire's radius.
    pub rm: f32,
    pub rw: f32,
    pub pitch: f32,
    /// Length of the closed (touching) coils at each end.
    pub closed: f32,
    /// Loops at both ends (an extension spring).
    pub hooks: bool,
}

impl Spring {
    pub fn half(&self) -> [f32; 2] {
        let hook = if self.hooks {
            2.0 * self.rm + self.rw
        } else {
            0.0
        };
        [self.hl + hook, self.rm + self.rw]
    }

    /// Turn coordinate (1 per coil) at `u`, and the local pitch.
    fn turns(&self, u: f32) -> (f32, f32) {
        let tight = 2.0 * self.rw * 1.02;
        let x = u + self.hl;
        let body = 2.0 * self.hl - 2.0 * self.closed;
        if x < self.closed {
            (x / tight, tight)
        } else if x < self.closed + body {
            (
                self.closed / tight + (x - self.closed) / self.pitch,
                self.pitch,
            )
        } else {
            (
                self.closed / tight + body / self.pitch + (x - self.closed - body) / tight,
                tight,
            )
        }
    }

    /// Distance across the wire to the nearest top (front) and bottom (back) strand.
    fn strands(&self, u: f32, v: f32) -> (f32, f32, f32, f32) {
        let c = (v / self.rm).clamp(-1.0, 1.0);
        let phi = c.acos();
        let sin = phi.sin().max(0.02);
        let (tau, p) = self.turns(u);
        let wrap = |x: f32| x - (x + 0.5).floor();
        let k = (p / (TAU * self.rm * sin)).min(5.0);
        let norm = (1.0 + k * k).sqrt();
        let top = wrap(tau - phi / TAU) * p / norm;
        let bot = wrap(tau + phi / TAU) * p / norm;
        (top, bot, phi, k)
    }

    pub fn outline(&self, u: f32, v: f32) -> f32 {
        let [_, hv] = self.half();
        let av = v.abs();
        let body = sd_box(u, v, self.hl, hv);
        let hooks = if self.hooks {
            let c = self.hl + self.rm;
            let d = len(u.abs() - c, v);
            (d - self.rm).abs() - self.rw
        } else {
            f32::MAX
        };
        if body > 0.0 {
            return body.min(hooks);
        }
        if av > self.rm {
            // The sides: the wire turning round.
            return body.max(av - self.rm - self.rw).min(hooks);
        }
        let (top, bot, _, _) = self.strands(u, v);
        let wire = top.abs().min(bot.abs()) - self.rw;
        wire.max(body).min(hooks)
    }

    pub fn eval(&self, u: f32, v: f32, aa: f32) -> Option<Surf> {
        let sd = self.outline(u, v);
        if sd > aa {
            return None;
        }
        let axis = self.rm + self.rw;
        let mut s = Surf::flat(sd, axis);
        if u.abs() > self.hl {
            // A hook loop, lying roughly flat.
            s.height = self.rw * 2.0;
            s.cyl = Some(0.0);
            return Some(s);
        }
        if v.abs() > self.rm {
            let x = ((v.abs() - self.rm) / self.rw).clamp(0.0, 0.97) * v.signum();
            s.height = axis + (1.0 - x * x).max(0.0).sqrt() * self.rw * 0.5;
            s.n = normalize([0.0, 0.6 + 0.4 * x.abs(), 0.4]);
            s.n[1] *= v.signum();
            s.cyl = Some(x);
            return Some(s);
        }
        let (top, bot, phi, k) = self.strands(u, v);
        let (d, front) = if top.abs() <= self.rw || top.abs() <= bot.abs() {
            (top, true)
        } else {
            (bot, false)
        };
        let t = (d / self.rw).clamp(-0.97, 0.97);
        let z = (1.0 - t * t).sqrt();
        let sp = phi.sin();
        let coil = if front {
            [0.0, phi.cos(), sp]
        } else {
            [0.0, phi.cos(), -sp]
        };
        // Across the strand: along u, leaning with the strand's slope.
        let (au, av) = (1.0 / (1.0 + k * k).sqrt(), -k / (1.0 + k * k).sqrt());
        let n = [
            coil[0] * z + au * t,
            coil[1] * z + av * t,
            coil[2].abs() * z + 0.35,
        ];
        s.n = normalize(n);
        s.cyl = Some(t);
        if front {
            s.height = axis + self.rm * sp + self.rw * z;
        } else {
            s.height = (axis - self.rm * sp + self.rw * z).max(0.2);
            s.shade = 0.55;
        }
        Some(s)
    }
}
