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
    /// Each haystack's distinct trainable classes.
    kinds: BTreeMap<usize, Vec<ClassId>>,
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
        let mut kinds: BTreeMap<usize, Vec<ClassId>> = BTreeMap::new();
        for (c, hs) in &haystacks {
            if classes.contains(c) {
                for &h in hs {
                    kinds.entry(h).or_default().push(*c);
                }
            }
        }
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
            kinds,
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

impl PairSampler {
    /// Switch pairs: the batch's haystacks come twice, each time with a needle of another
    /// kind that it holds (the switch test as a training signal: the same image must give
    /// two different maps, so the map has to follow the needle). A haystack with only one
    /// trainable kind comes once. Needle kinds still vary across the batch (Task 4).
    pub fn switch_batch(&self, rng: &mut Rng, size: usize) -> Vec<Pair> {
        let mut out = Vec::with_capacity(size);
        let mut order = self.classes.clone();
        let mut guard = 0;
        while out.len() < size && guard < 64 {
            guard += 1;
            rng.shuffle(&mut order);
            for &class in &order {
                if out.len() >= size {
                    break;
                }
                let n = &self.needles[&class];
                let h = &self.haystacks[&class];
                let haystack = h[rng.below(h.len())];
                out.push(Pair {
                    needle: n[rng.below(n.len())],
                    haystack,
                    class,
                });
                let others: Vec<ClassId> = self.kinds[&haystack]
                    .iter()
                    .copied()
                    .filter(|&k| k != class)
                    .collect();
                if out.len() < size && !others.is_empty() {
                    let other = others[rng.below(others.len())];
                    let n = &self.needles[&other];
                    out.push(Pair {
                        needle: n[rng.below(n.len())],
                        haystack,
                        class: other,
                    });
                }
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

    #[test]
    fn switch_batches_ask_each_haystack_for_two_kinds_it_holds() {
        let samples = vec![
            s(&[0]),
            s(&[1]),
            s(&[2]),
            s(&[0, 1]),
            s(&[1, 2]),
            s(&[0, 2, 2]),
            s(&[3, 3]),
            s(&[3]),
        ];
        let sp = PairSampler::new(&samples, &[]).unwrap();
        let mut rng = Rng::new(5);
        for _ in 0..50 {
            let b = sp.switch_batch(&mut rng, 6);
            assert_eq!(b.len(), 6);
            for p in &b {
                assert_eq!(samples[p.needle].classes, vec![p.class]);
                assert!(samples[p.haystack].classes.contains(&p.class));
            }
            // Haystacks with two kinds are asked for both, one after the other.
            let switched = b
                .windows(2)
                .filter(|w| w[0].haystack == w[1].haystack && w[0].class != w[1].class)
                .count();
            assert!(switched >= 2, "{b:?}");
        }
    }
}
