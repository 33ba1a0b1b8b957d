//! Needle/haystack pair sampling. A needle is a single-part image of class c; its haystack
//! is an image with two or more parts, one of which is c. Each batch draws its needle
//! classes without replacement, so a batch holds as many different kinds as it can:
//! Task 4 (vector spread) needs several kinds per batch to push kinds apart.

use std::collections::BTreeMap;

use crate::domain::{ClassId, Rng};

use super::TrainError;

/// What the sampler needs to know of each image: the classes of its parts.
#[derive(Debug, Clone)]
pub struct SampleClasses {
    pub classes: Vec<ClassId>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pair {
    pub needle: usize,
    pub haystack: usize,
    pub class: ClassId,
}

#[derive(Debug, Clone)]
pub struct PairSampler {
    needles: BTreeMap<ClassId, Vec<usize>>,
    haystacks: BTreeMap<ClassId, Vec<usize>>,
    classes: Vec<ClassId>,
}

impl PairSampler {
    /// Images that show a held-out class are left out entirely (needle and haystack), so
    /// the network never sees a held-out part during training.
    pub fn new(samples: &[SampleClasses], holdout: &[ClassId]) -> Result<Self, TrainError> {
        let mut needles: BTreeMap<ClassId, Vec<usize>> = BTreeMap::new();
        let mut haystacks: BTreeMap<ClassId, Vec<usize>> = BTreeMap::new();
        for (i, s) in samples.iter().enumerate() {
            if s.classes.is_empty() || s.classes.iter().any(|c| holdout.contains(c)) {
                continue;
            }
            if s.classes.len() == 1 {
                needles.entry(s.classes[0]).or_default().push(i);
            } else {
                let mut seen: Vec<ClassId> = s.classes.clone();
                seen.sort();
                seen.dedup();
                for c in seen {
                    haystacks.entry(c).or_default().push(i);
                }
            }
        }
        let classes: Vec<ClassId> = needles
            .keys()
            .filter(|c| haystacks.contains_key(c))
            .copied()
            .collect();
        if classes.is_empty() {
            return Err(TrainError::Data(
                "no training pairs: the data needs single-part images (needles) and \
                 multi-part images (haystacks) that share a class"
                    .into(),
            ));
        }
        Ok(Self {
            needles,
            haystacks,
            classes,
        })
    }

    /// Classes that can be trained (they have needles and haystacks).
    pub fn classes(&self) -> &[ClassId] {
        &self.classes
    }

    pub fn pair_count(&self) -> usize {
        self.classes
            .iter()
            .map(|c| self.needles[c].len() * self.haystacks[c].len())
            .sum()
    }

    pub fn batch(&self, rng: &mut Rng, size: usize) -> Vec<Pair> {
        let mut out = Vec::with_capacity(size);
        let mut order = self.classes.clone();
        while out.len() < size {
            rng.shuffle(&mut order);
            for &class in order.iter().take(size - out.len()) {
                let n = &self.needles[&class];
                let h = &self.haystacks[&class];
                out.push(Pair {
                    needle: n[rng.below(n.len())],
                    haystack: h[rng.below(h.len())],
                    class,
                });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(cs: &[u32]) -> SampleClasses {
        SampleClasses {
            classes: cs.iter().map(|&c| ClassId(c)).collect(),
        }
    }

    #[test]
    fn pairs_share_the_class_and_holdout_is_excluded() {
        let samples = vec![
            s(&[0]),
            s(&[1]),
            s(&[2]),
            s(&[0, 1]),
            s(&[1, 2]),
            s(&[0, 2, 1]),
            s(&[3]),
            s(&[3, 0]),
        ];
        let sampler = PairSampler::new(&samples, &[ClassId(2)]).unwrap();
        assert_eq!(sampler.classes(), &[ClassId(0), ClassId(1), ClassId(3)]);
        let mut rng = Rng::new(1);
        for _ in 0..50 {
            let b = sampler.batch(&mut rng, 6);
            assert_eq!(b.len(), 6);
            // Three classes, six slots: each class exactly twice.
            for c in sampler.classes() {
                assert_eq!(b.iter().filter(|p| p.class == *c).count(), 2);
            }
            for p in b {
                assert_eq!(samples[p.needle].classes, vec![p.class]);
                assert!(samples[p.haystack].classes.contains(&p.class));
                for i in [p.needle, p.haystack] {
                    assert!(
                        !samples[i].classes.contains(&ClassId(2)),
                        "held-out class leaked"
                    );
                }
            }
        }
    }

    #[test]
    fn no_pairs_is_a_clear_error() {
        let e = PairSampler::new(&[s(&[0]), s(&[1, 2])], &[]).unwrap_err();
        assert!(e.to_string().contains("no training pairs"));
    }
}
