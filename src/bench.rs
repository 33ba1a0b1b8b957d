//! The arithmetic of the network (multiply-accumulates per pass, from the preset's table),
//! so that benchmarks can state achieved GFLOP/s against the machine's ceiling.

use crate::model::preset::{Channels, Preset};

/// Multiply-accumulates of one image through each pass.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Macs {
    /// Encoder stacks 1-6 (shared by both passes).
    pub encoder: u64,
    /// Stacks 7-8: the needle vector's head.
    pub head: u64,
    /// The transposed-conv decoder.
    pub decoder: u64,
}

impl Macs {
    pub fn needle_pass(&self) -> u64 {
        self.encoder + self.head
    }
    pub fn gated_pass(&self) -> u64 {
        self.encoder + self.decoder
    }
    /// One training iteration with all four tasks at `batch`: the needle pass, three gated
    /// passes (Tasks 1-3), each forward plus about twice that backward.
    pub fn train_iteration_flops(&self, batch: usize) -> f64 {
        let fwd = self.needle_pass() + 3 * self.gated_pass();
        2.0 * 3.0 * fwd as f64 * batch as f64
    }
}

pub fn macs(p: &Preset, channels: Channels) -> Macs {
    let sizes = p.stack_sizes();
    let mut cin = channels.in_channels() as u64;
    let mut encoder = 0u64;
    for (k, stack) in p.stacks.iter().enumerate() {
        let (h, w) = sizes[k];
        for &cout in stack {
            encoder += 9 * cin * cout as u64 * (h * w) as u64;
            cin = cout as u64;
        }
    }
    let c6 = cin;
    let (kh, kw) = p.head_kernel();
    let mut head = 0u64;
    for (i, &cout) in p.head.iter().enumerate() {
        let k = if i == 0 { (kh * kw) as u64 } else { 1 };
        head += k * cin * cout as u64;
        cin = cout as u64;
    }
    let v = p.vector_len() as u64;
    for _ in 0..p.vector_convs {
        head += cin * v;
        cin = v;
    }
    let area = |k: usize| (sizes[k].0 * sizes[k].1) as u64;
    let (d0, d1) = (p.decoder[0] as u64, p.decoder[1] as u64);
    let decoder = 16 * c6 * d0 * area(5) + 16 * d0 * d1 * area(4) + 256 * d1 * 2 * area(3);
    Macs {
        encoder,
        head,
        decoder,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_preset_has_the_codes_arithmetic() {
        // original-code.md §2: needle pass ≈ 29.28 GMAC, gated haystack pass ≈ 31.62 GMAC.
        let m = macs(&Preset::paper(), Channels::Rgbd);
        let g = |x: u64| x as f64 / 1e9;
        assert!((g(m.encoder) - 29.10).abs() < 0.01, "{}", g(m.encoder));
        assert!((g(m.needle_pass()) - 29.28).abs() < 0.01, "{}", g(m.needle_pass()));
        assert!((g(m.gated_pass()) - 31.62).abs() < 0.01, "{}", g(m.gated_pass()));
        assert!((g(m.decoder) - 2.517).abs() < 0.002);
    }
}
