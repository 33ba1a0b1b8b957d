//! Which needle is asked for in which haystack: the paper's protocol, from the classes of
//! every scene alone (no pixels), deterministic for a seed.
//!
//! - **Hold-out** {A, B}: evaluation needles are single-part images of A or B; evaluation
//!   haystacks are images that contain both A and B and at most
//!   [`ProtocolOptions::max_distractors`] parts of known classes. Every evaluation haystack
//!   is queried once per part kind it contains: the held-out kinds with a held-out needle
//!   (the one-shot queries) and the known kinds with a known needle (the "same for known
//!   parts" queries, reported separately). Together they are the switch test's queries.
//!   Training never sees these images: the pair sampler leaves out every image that shows
//!   a held-out class.
//! - **Re-training** (no hold-out): a fixed-seed 4:1 split of the images
//!   ([`split_80_20`]); the queries come from the fifth: its multi-part images, each
//!   queried once per kind it contains with a needle of that kind from the fifth.
//!
//! The needle of a query is drawn from that kind's needles by a generator seeded with
//! (seed, haystack, class) alone, so capping the number of haystacks does not change the
//! other draws.

use serde::{Deserialize, Serialize};

use super::EvalError;
use crate::domain::{ClassId, ClassTable, Rng};

/// Whether the queried kind was held out of training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryKind {
    HeldOut,
    Known,
}

/// One needle asked for in one haystack (indices into the data's scenes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Query {
    pub needle: usize,
    pub haystack: usize,
    pub class: ClassId,
    pub kind: QueryKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// The paper's one-shot protocol with two held-out classes.
    Holdout,
    /// The re-training case: all classes known, a 4:1 split of the images.
    Split,
    /// A dataset's own one-shot episodes (`needle synth --episodes`): each names its needle,
    /// its haystack and the wanted kind, plus a needle per other kind of the haystack (the
    /// switch test). Every kind counts as held out: an episode set is made of kinds the
    /// model was not trained on.
    Episodes,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProtocolOptions {
    /// Needles drawn per (haystack, kind); each is its own query.
    pub needles_per_query: usize,
    /// Most known parts an evaluation haystack may hold (the paper: 10).
    pub max_distractors: usize,
    /// At most this many queries: haystacks are taken in a seeded order until the next
    /// one would pass the limit (a haystack's queries are never split, so the switch
    /// test stays complete).
    pub max_queries: Option<usize>,
}

impl Default for ProtocolOptions {
    fn default() -> Self {
        Self {
            needles_per_query: 1,
            max_distractors: 10,
            max_queries: None,
        }
    }
}

/// The queries of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    pub mode: Mode,
    pub holdout: Vec<ClassId>,
    pub seed: u64,
    /// Grouped by haystack (in ascending haystack order), classes ascending within one.
    pub queries: Vec<Query>,
    /// The evaluation haystacks that have queries, ascending.
    pub haystacks: Vec<usize>,
    /// Every needle used by a query, ascending (the retrieval pool).
    pub needles: Vec<usize>,
    /// Kinds present in an evaluation haystack that had no needle to ask with.
    pub skipped: usize,
    /// Evaluation haystacks before the `max_queries` cap.
    pub haystacks_available: usize,
    /// Episodes whose haystack holds no part of the needle's kind (needle, haystack): a
    /// right answer finds nothing. Only in [`Mode::Episodes`].
    #[serde(default)]
    pub absent: Vec<(usize, usize)>,
}

impl Protocol {
    /// Every scene the evaluation must load.
    pub fn scenes(&self) -> Vec<usize> {
        let mut v: Vec<usize> = self
            .needles
            .iter()
            .chain(&self.haystacks)
            .copied()
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    pub fn count(&self, kind: QueryKind) -> usize {
        self.queries.iter().filter(|q| q.kind == kind).count()
    }
}

/// What `--holdout` asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HoldoutSpec {
    /// No hold-out: the re-training split.
    None,
    Pair(ClassId, ClassId),
    /// Every pair of classes (78 for the 13 RoboCup@Work parts).
    All,
}

/// Parses `--holdout`: empty, `all`, or two different class names separated by a comma.
pub fn parse_holdout(s: Option<&str>, classes: &ClassTable) -> Result<HoldoutSpec, EvalError> {
    let Some(s) = s.map(str::trim).filter(|s| !s.is_empty()) else {
        return Ok(HoldoutSpec::None);
    };
    if s.eq_ignore_ascii_case("all") {
        return Ok(HoldoutSpec::All);
    }
    let names: Vec<&str> = s
        .split(',')
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .collect();
    let ids = names
        .iter()
        .map(|n| {
            classes.id(n).ok_or_else(|| {
                EvalError::BadInput(format!(
                    "unknown class {n:?} in --holdout (known: {})",
                    classes.names().join(", ")
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    match ids.as_slice() {
        [a, b] if a != b => Ok(HoldoutSpec::Pair(*a.min(b), *a.max(b))),
        _ => Err(EvalError::BadInput(
            "--holdout takes two different classes (A,B) or all".into(),
        )),
    }
}

/// Every unordered pair of classes, in order: C(n, 2) of them.
pub fn all_pairs(classes: &ClassTable) -> Vec<(ClassId, ClassId)> {
    let n = classes.len() as u32;
    (0..n)
        .flat_map(|a| (a + 1..n).map(move |b| (ClassId(a), ClassId(b))))
        .collect()
}

pub use crate::domain::split::split_80_20;

fn distinct(classes: &[ClassId]) -> Vec<ClassId> {
    let mut v = classes.to_vec();
    v.sort();
    v.dedup();
    v
}

/// Needles (single-part images) by class, among `pool`.
fn needles_by_class(scenes: &[Vec<ClassId>], pool: &[usize]) -> Vec<(ClassId, Vec<usize>)> {
    let mut m: std::collections::BTreeMap<ClassId, Vec<usize>> = Default::default();
    for &i in pool {
        if let [c] = scenes[i].as_slice() {
            m.entry(*c).or_default().push(i);
        }
    }
    m.into_iter().collect()
}

fn draw(pool: &[usize], k: usize, seed: u64, haystack: usize, class: ClassId) -> Vec<usize> {
    let mut rng = Rng::derive(seed, ((haystack as u64) << 20) ^ class.0 as u64 ^ 0xD2A3);
    let mut v = pool.to_vec();
    rng.shuffle(&mut v);
    v.truncate(k.max(1));
    v
}

fn build(
    mode: Mode,
    scenes: &[Vec<ClassId>],
    holdout: &[ClassId],
    haystacks: Vec<usize>,
    needle_pool: &[usize],
    seed: u64,
    opts: &ProtocolOptions,
) -> Protocol {
    let needles = needles_by_class(scenes, needle_pool);
    let needles_of = |c: ClassId| {
        needles
            .iter()
            .find(|(k, _)| *k == c)
            .map(|(_, v)| v.as_slice())
    };
    let available = haystacks.len();
    let mut order = haystacks;
    Rng::derive(seed, 0x000A_4DE5).shuffle(&mut order);
    let mut chosen: Vec<(usize, Vec<Query>, usize)> = Vec::new();
    let mut total = 0usize;
    for h in order {
        let mut qs = Vec::new();
        let mut skipped = 0;
        for c in distinct(&scenes[h]) {
            let kind = if holdout.contains(&c) {
                QueryKind::HeldOut
            } else {
                QueryKind::Known
            };
            match needles_of(c).filter(|p| !p.is_empty()) {
                Some(pool) => {
                    for n in draw(pool, opts.needles_per_query, seed, h, c) {
                        qs.push(Query {
                            needle: n,
                            haystack: h,
                            class: c,
                            kind,
                        });
                    }
                }
                None => skipped += 1,
            }
        }
        if qs.is_empty() {
            continue;
        }
        if let Some(max) = opts.max_queries {
            if total + qs.len() > max {
                continue;
            }
        }
        total += qs.len();
        chosen.push((h, qs, skipped));
    }
    chosen.sort_by_key(|(h, _, _)| *h);
    let mut used: Vec<usize> = chosen
        .iter()
        .flat_map(|(_, q, _)| q.iter().map(|q| q.needle))
        .collect();
    used.sort_unstable();
    used.dedup();
    Protocol {
        mode,
        holdout: holdout.to_vec(),
        seed,
        haystacks: chosen.iter().map(|(h, _, _)| *h).collect(),
        skipped: chosen.iter().map(|(_, _, s)| s).sum(),
        queries: chosen.into_iter().flat_map(|(_, q, _)| q).collect(),
        needles: used,
        haystacks_available: available,
        absent: Vec::new(),
    }
}

/// The paper's one-shot protocol for the held-out classes `holdout` (two of them). Errors
/// when the data has no evaluation haystack or no needle of a held-out class.
pub fn holdout_protocol(
    scenes: &[Vec<ClassId>],
    holdout: &[ClassId],
    seed: u64,
    opts: &ProtocolOptions,
    classes: &ClassTable,
) -> Result<Protocol, EvalError> {
    let name = |c: &ClassId| classes.name(*c).unwrap_or("?").to_string();
    let all: Vec<usize> = (0..scenes.len()).collect();
    let haystacks: Vec<usize> = all
        .iter()
        .copied()
        .filter(|&i| {
            let s = &scenes[i];
            s.len() >= 2
                && holdout.iter().all(|h| s.contains(h))
                && s.iter().filter(|c| !holdout.contains(c)).count() <= opts.max_distractors
        })
        .collect();
    let names: Vec<String> = holdout.iter().map(name).collect();
    if haystacks.is_empty() {
        return Err(EvalError::Data(format!(
            "the data has no haystack that shows both held-out parts ({}) with at most {} others",
            names.join(" and "),
            opts.max_distractors
        )));
    }
    for h in holdout {
        if !all.iter().any(|&i| scenes[i].as_slice() == [*h]) {
            return Err(EvalError::Data(format!(
                "the data has no needle (single-part image) of the held-out class {}",
                name(h)
            )));
        }
    }
    Ok(build(
        Mode::Holdout,
        scenes,
        holdout,
        haystacks,
        &all,
        seed,
        opts,
    ))
}

/// The re-training protocol: the evaluation fifth of [`split_80_20`] (by `ids`).
pub fn split_protocol<S: AsRef<str>>(
    scenes: &[Vec<ClassId>],
    ids: &[S],
    seed: u64,
    opts: &ProtocolOptions,
) -> Result<Protocol, EvalError> {
    let (_, eval) = split_80_20(ids, seed);
    let haystacks: Vec<usize> = eval
        .iter()
        .copied()
        .filter(|&i| scenes[i].len() >= 2)
        .collect();
    let p = build(Mode::Split, scenes, &[], haystacks, &eval, seed, opts);
    if p.queries.is_empty() {
        return Err(EvalError::Data(
            "the evaluation fifth of the data has no haystack with a needle of one of its kinds; \
             the data needs more single-part and multi-part images"
                .into(),
        ));
    }
    Ok(p)
}

/// [`split_protocol`] with more needles to ask with: `extra_needles` (indices into `scenes`
/// past the split's `ids`, such as the workspace's prototypes, or training-side images)
/// join the evaluation fifth's single-part images in the needle pool. The haystacks are
/// the evaluation fifth's, as in [`split_protocol`].
pub fn split_protocol_with_needles<S: AsRef<str>>(
    scenes: &[Vec<ClassId>],
    ids: &[S],
    seed: u64,
    opts: &ProtocolOptions,
    extra_needles: &[usize],
) -> Result<Protocol, EvalError> {
    if ids.len() > scenes.len() || extra_needles.iter().any(|&i| i >= scenes.len()) {
        return Err(EvalError::Data("a needle index is past the scenes".into()));
    }
    let (_, eval) = split_80_20(ids, seed);
    let haystacks: Vec<usize> = eval
        .iter()
        .copied()
        .filter(|&i| scenes[i].len() >= 2)
        .collect();
    let mut pool = eval.clone();
    pool.extend_from_slice(extra_needles);
    pool.sort_unstable();
    pool.dedup();
    let p = build(Mode::Split, scenes, &[], haystacks, &pool, seed, opts);
    if p.queries.is_empty() {
        return Err(EvalError::Data(
            "the evaluation fifth of the data has no haystack with a needle of one of its kinds"
                .into(),
        ));
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::sampler::{PairSampler, SampleClasses};

    fn c(v: &[u32]) -> Vec<ClassId> {
        v.iter().map(|&x| ClassId(x)).collect()
    }

    /// 6 classes; needles of every class; haystacks with and without the held-out pair.
    fn scenes() -> Vec<Vec<ClassId>> {
        let mut s = Vec::new();
        for k in 0..6u32 {
            s.push(c(&[k]));
            s.push(c(&[k]));
        }
        s.push(c(&[0, 1])); // 12: both held out, no distractor
        s.push(c(&[0, 1, 2, 3])); // 13: two distractors
        s.push(c(&[0, 2, 3])); // 14: only one held-out
        s.push(c(&[2, 3, 4])); // 15: none held out
        s.push(c(&[1, 0, 5, 5, 4])); // 16: distractors 5, 5, 4
        s.push(c(&[0, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5])); // 17: 10 distractors
        s.push(c(&[0, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5])); // 18: 11: too many
        s
    }

    fn table() -> ClassTable {
        ClassTable::new((0..6).map(|k| format!("C{k}")).collect())
    }

    #[test]
    fn holdout_haystacks_hold_both_parts_and_distractors() {
        let s = scenes();
        let hold = [ClassId(0), ClassId(1)];
        let p = holdout_protocol(&s, &hold, 7, &ProtocolOptions::default(), &table()).unwrap();
        assert_eq!(p.haystacks, vec![12, 13, 16, 17]);
        assert_eq!(p.haystacks_available, 4);
        // once per kind present
        let per = |h: usize| p.queries.iter().filter(|q| q.haystack == h).count();
        assert_eq!((per(12), per(13), per(16), per(17)), (2, 4, 4, 6));
        // distractors are present in the evaluation haystacks
        assert!(p.queries.iter().any(|q| q.kind == QueryKind::Known));
        for q in &p.queries {
            assert_eq!(s[q.needle], vec![q.class], "a needle shows its class alone");
            assert!(s[q.haystack].contains(&q.class));
            assert!(hold.iter().all(|h| s[q.haystack].contains(h)));
            assert_eq!(q.kind == QueryKind::HeldOut, hold.contains(&q.class));
        }
        assert_eq!(p.count(QueryKind::HeldOut), 8);
        // deterministic for a seed
        let again = holdout_protocol(&s, &hold, 7, &ProtocolOptions::default(), &table()).unwrap();
        assert_eq!(p, again);
        assert_eq!(p.skipped, 0);
    }

    #[test]
    fn no_evaluation_image_is_in_a_training_pair() {
        let s = scenes();
        let hold = [ClassId(0), ClassId(1)];
        let p = holdout_protocol(&s, &hold, 3, &ProtocolOptions::default(), &table()).unwrap();
        let samples: Vec<SampleClasses> = s
            .iter()
            .map(|cs| SampleClasses {
                classes: cs.clone(),
            })
            .collect();
        let sampler = PairSampler::new(&samples, &hold).unwrap();
        assert!(sampler.classes().iter().all(|c| !hold.contains(c)));
        let mut rng = Rng::new(1);
        for _ in 0..200 {
            for pair in sampler.batch(&mut rng, 6) {
                assert!(
                    !p.haystacks.contains(&pair.haystack),
                    "an eval haystack is trained on"
                );
                for i in [pair.needle, pair.haystack] {
                    assert!(
                        hold.iter().all(|h| !s[i].contains(h)),
                        "a held-out part is trained on"
                    );
                }
                let held_needle = p
                    .queries
                    .iter()
                    .any(|q| q.kind == QueryKind::HeldOut && q.needle == pair.needle);
                assert!(!held_needle);
            }
        }
    }

    #[test]
    fn max_queries_keeps_haystacks_whole_and_draws_stable() {
        let s = scenes();
        let hold = [ClassId(0), ClassId(1)];
        let full = holdout_protocol(&s, &hold, 7, &ProtocolOptions::default(), &table()).unwrap();
        let opts = ProtocolOptions {
            max_queries: Some(7),
            ..Default::default()
        };
        let p = holdout_protocol(&s, &hold, 7, &opts, &table()).unwrap();
        assert!(p.queries.len() <= 7 && !p.queries.is_empty());
        for h in &p.haystacks {
            let a: Vec<_> = p.queries.iter().filter(|q| q.haystack == *h).collect();
            let b: Vec<_> = full.queries.iter().filter(|q| q.haystack == *h).collect();
            assert_eq!(
                a, b,
                "a capped haystack keeps all its queries and the same needles"
            );
        }
        let two = ProtocolOptions {
            needles_per_query: 2,
            ..Default::default()
        };
        let p2 = holdout_protocol(&s, &hold, 7, &two, &table()).unwrap();
        assert_eq!(p2.queries.len(), 2 * full.queries.len());
    }

    #[test]
    fn missing_parts_are_clear_errors_or_skips() {
        let s = scenes();
        let e = holdout_protocol(
            &s[..12],
            &[ClassId(0), ClassId(1)],
            1,
            &Default::default(),
            &table(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("no haystack"), "{e}");
        let mut s2 = s.clone();
        s2[0] = c(&[5]);
        s2[1] = c(&[5]);
        let e = holdout_protocol(
            &s2,
            &[ClassId(0), ClassId(1)],
            1,
            &Default::default(),
            &table(),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("no needle") && e.to_string().contains("C0"),
            "{e}"
        );
        // a known kind without needles is skipped, not an error
        let mut s3 = s.clone();
        s3[4] = c(&[0]);
        s3[5] = c(&[0]);
        let p = holdout_protocol(
            &s3,
            &[ClassId(0), ClassId(1)],
            1,
            &Default::default(),
            &table(),
        )
        .unwrap();
        assert!(p.skipped > 0);
        assert!(p.queries.iter().all(|q| q.class != ClassId(2)));
    }

    #[test]
    fn split_is_four_to_one_deterministic_and_disjoint() {
        let ids: Vec<String> = (0..103).map(|i| format!("scene-{i:03}")).collect();
        let (tr, ev) = split_80_20(&ids, 5);
        assert_eq!(ev.len(), 20);
        assert_eq!(tr.len() + ev.len(), 103);
        assert!(ev.iter().all(|i| !tr.contains(i)));
        assert_eq!(split_80_20(&ids, 5), (tr.clone(), ev.clone()));
        assert_ne!(split_80_20(&ids, 6).1, ev);
        // the same ids in another order give the same images
        let mut rev = ids.clone();
        rev.reverse();
        let (_, ev2) = split_80_20(&rev, 5);
        let mut a: Vec<&String> = ev.iter().map(|&i| &ids[i]).collect();
        let mut b: Vec<&String> = ev2.iter().map(|&i| &rev[i]).collect();
        a.sort();
        b.sort();
        assert_eq!(a, b);
        assert_eq!(split_80_20::<String>(&[], 1), (vec![], vec![]));
    }

    #[test]
    fn split_protocol_queries_come_from_the_fifth() {
        let mut s = Vec::new();
        for i in 0..200u32 {
            s.push(if i % 2 == 0 {
                c(&[i % 4])
            } else {
                c(&[i % 4, (i + 1) % 4])
            });
        }
        let ids: Vec<String> = (0..200).map(|i| i.to_string()).collect();
        let p = split_protocol(&s, &ids, 1, &Default::default()).unwrap();
        let (_, ev) = split_80_20(&ids, 1);
        assert!(!p.queries.is_empty());
        for q in &p.queries {
            assert!(ev.contains(&q.needle) && ev.contains(&q.haystack));
            assert_eq!(q.kind, QueryKind::Known);
        }
        assert!(p.holdout.is_empty());
    }

    #[test]
    fn extra_needles_join_the_pool_but_haystacks_stay_in_the_fifth() {
        // 40 multi-part frames (no needle among them) and 3 prototypes after them.
        let mut s: Vec<Vec<ClassId>> = (0..40u32).map(|i| c(&[i % 3, (i + 1) % 3])).collect();
        let ids: Vec<String> = (0..40).map(|i| i.to_string()).collect();
        assert!(split_protocol(&s, &ids, 1, &Default::default()).is_err());
        for k in 0..3 {
            s.push(c(&[k]));
        }
        let extra = [40, 41, 42];
        let p = split_protocol_with_needles(&s, &ids, 1, &Default::default(), &extra).unwrap();
        let (_, ev) = split_80_20(&ids, 1);
        assert!(!p.queries.is_empty());
        for q in &p.queries {
            assert!(ev.contains(&q.haystack));
            assert!(extra.contains(&q.needle));
            assert_eq!(s[q.needle], vec![q.class]);
        }
        assert!(split_protocol_with_needles(&s, &ids, 1, &Default::default(), &[99]).is_err());
    }

    #[test]
    fn parse_holdout_cases() {
        let t = ClassTable::robocup();
        assert_eq!(parse_holdout(None, &t).unwrap(), HoldoutSpec::None);
        assert_eq!(parse_holdout(Some(" all "), &t).unwrap(), HoldoutSpec::All);
        assert_eq!(
            parse_holdout(Some("M20,distance_tube"), &t).unwrap(),
            HoldoutSpec::Pair(ClassId(3), ClassId(6))
        );
        let e = parse_holdout(Some("M20,Gear"), &t).unwrap_err();
        assert!(matches!(e, EvalError::BadInput(_)) && e.to_string().contains("Gear"));
        assert!(parse_holdout(Some("M20"), &t).is_err());
        assert!(parse_holdout(Some("M20,M20"), &t).is_err());
        assert!(parse_holdout(Some("M20,M30,Axis"), &t).is_err());
        assert_eq!(all_pairs(&t).len(), 78);
    }
}

/// One episode of a dataset, by scene index: the wanted kind's needle and haystack, a
/// needle of each other kind in the haystack, and whether the haystack lacks the kind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeRef {
    pub class: ClassId,
    pub needle: usize,
    pub haystack: usize,
    pub switch_needles: Vec<(ClassId, usize)>,
    pub absent: bool,
}

/// The protocol of a dataset's episodes: one query per episode (its needle in its
/// haystack) and one per switch needle (the same haystack asked for each other kind it
/// holds), all counted as held-out kinds; episodes without the kind go to
/// [`Protocol::absent`]. A haystack shared by several episodes is asked once per (kind,
/// needle). `max_queries` caps as elsewhere (never splitting a haystack's queries).
pub fn episode_protocol(
    episodes: &[EpisodeRef],
    seed: u64,
    opts: &ProtocolOptions,
) -> Result<Protocol, EvalError> {
    let mut by_hay: std::collections::BTreeMap<usize, Vec<Query>> = Default::default();
    let mut absent = Vec::new();
    for e in episodes {
        if e.absent {
            absent.push((e.needle, e.haystack));
            continue;
        }
        let qs = by_hay.entry(e.haystack).or_default();
        let mut push = |class: ClassId, needle: usize| {
            let q = Query {
                needle,
                haystack: e.haystack,
                class,
                kind: QueryKind::HeldOut,
            };
            if !qs.contains(&q) {
                qs.push(q);
            }
        };
        push(e.class, e.needle);
        for &(c, n) in &e.switch_needles {
            push(c, n);
        }
    }
    let available = by_hay.len();
    // Haystacks in a seeded order until the cap, then back in ascending order.
    let mut order: Vec<usize> = by_hay.keys().copied().collect();
    Rng::derive(seed, 0xE915_0DE5).shuffle(&mut order);
    let mut taken = Vec::new();
    let mut count = 0usize;
    for h in order {
        let n = by_hay[&h].len();
        if opts.max_queries.is_some_and(|m| count + n > m) {
            break;
        }
        count += n;
        taken.push(h);
    }
    taken.sort_unstable();
    let mut queries = Vec::new();
    for h in &taken {
        let mut qs = by_hay[h].clone();
        qs.sort_by_key(|q| (q.class, q.needle));
        queries.extend(qs);
    }
    if queries.is_empty() && absent.is_empty() {
        return Err(EvalError::Data(
            "the dataset's episodes ask no query (every haystack lacks its kind, or the cap is 0)"
                .into(),
        ));
    }
    let mut needles: Vec<usize> = queries.iter().map(|q| q.needle).collect();
    needles.extend(absent.iter().map(|a| a.0));
    needles.sort_unstable();
    needles.dedup();
    let mut haystacks = taken;
    haystacks.extend(absent.iter().map(|a| a.1));
    haystacks.sort_unstable();
    haystacks.dedup();
    Ok(Protocol {
        mode: Mode::Episodes,
        holdout: Vec::new(),
        seed,
        queries,
        haystacks,
        needles,
        skipped: 0,
        haystacks_available: available,
        absent,
    })
}

#[cfg(test)]
mod episode_tests {
    use super::*;

    fn ep(
        class: u32,
        needle: usize,
        haystack: usize,
        switch: &[(u32, usize)],
        absent: bool,
    ) -> EpisodeRef {
        EpisodeRef {
            class: ClassId(class),
            needle,
            haystack,
            switch_needles: switch.iter().map(|&(c, n)| (ClassId(c), n)).collect(),
            absent,
        }
    }

    #[test]
    fn episodes_give_their_queries_and_the_switch_queries() {
        let eps = [
            ep(0, 10, 1, &[(1, 11), (2, 12)], false),
            ep(3, 13, 2, &[(4, 14)], false),
            ep(5, 15, 3, &[], true),
        ];
        let p = episode_protocol(&eps, 1, &ProtocolOptions::default()).unwrap();
        assert_eq!(p.mode, Mode::Episodes);
        assert_eq!(p.queries.len(), 5);
        assert!(p.queries.iter().all(|q| q.kind == QueryKind::HeldOut));
        // Grouped by haystack, kinds ascending.
        let firsts: Vec<(usize, u32)> = p.queries.iter().map(|q| (q.haystack, q.class.0)).collect();
        assert_eq!(firsts, vec![(1, 0), (1, 1), (1, 2), (2, 3), (2, 4)]);
        assert_eq!(p.absent, vec![(15, 3)]);
        assert_eq!(p.needles, vec![10, 11, 12, 13, 14, 15]);
        assert_eq!(p.haystacks, vec![1, 2, 3]);
        assert_eq!(p.haystacks_available, 2);
        // A cap keeps whole haystacks: 3 queries fit one haystack of 3 or of 2, not both.
        let capped = episode_protocol(
            &eps,
            1,
            &ProtocolOptions {
                max_queries: Some(3),
                ..Default::default()
            },
        )
        .unwrap();
        assert!(capped.queries.len() == 3 || capped.queries.len() == 2);
        let hs: std::collections::BTreeSet<usize> =
            capped.queries.iter().map(|q| q.haystack).collect();
        assert_eq!(hs.len(), 1);
        // Nothing to ask is an error.
        assert!(episode_protocol(&[], 1, &ProtocolOptions::default()).is_err());
    }
}
