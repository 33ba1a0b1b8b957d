//! Which part kinds exist and which may appear: the RoboCup@Work kinds and the procedural
//! ones by id, their class names (`Axis`, `p00042`, and `p00042.v1` for a kind's shape in
//! another colour), lists of kinds as people type them (`p03700-p03999,Axis,M20`), and the
//! validated pool an episode draws from (held-out kinds removed, evaluation kinds kept).
//! Knows names and sets only; nothing of shapes or pixels.

use std::fmt;
use std::str::FromStr;

use super::super::DataError;
use super::procedural::kind_name;
use crate::domain::ROBOCUP_CLASSES;

/// How many procedural kinds `needle synth` and the training stream use unless told.
pub const DEFAULT_PROCEDURAL_KINDS: u32 = 4000;
/// Ids stay five digits wide in names.
pub const MAX_PROCEDURAL_KINDS: u32 = 100_000;

/// One part kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum KindRef {
    /// One of the 13 RoboCup@Work parts, by its index in [`ROBOCUP_CLASSES`].
    Robocup(u8),
    /// Procedural kind `id`, drawn by [`super::procedural::kind`].
    Procedural(u32),
}

impl KindRef {
    pub fn name(self) -> String {
        match self {
            KindRef::Robocup(i) => ROBOCUP_CLASSES[(i as usize).min(12)].to_string(),
            KindRef::Procedural(id) => kind_name(id),
        }
    }

    /// The class name of this kind's shape in its material `k` (`p00042.v1`, `Motor.v2`).
    pub fn variant_name(self, k: u32) -> String {
        format!("{}.v{k}", self.name())
    }

    /// A class name back to its kind and variant (0 = the kind itself); `None` for names
    /// that are not kinds.
    pub fn parse_class(name: &str) -> Option<(KindRef, u32)> {
        let (base, variant) = match name.rsplit_once(".v") {
            Some((b, v)) => (b, v.parse::<u32>().ok().filter(|&k| k > 0)?),
            None => (name, 0),
        };
        if let Some(i) = ROBOCUP_CLASSES.iter().position(|c| *c == base) {
            return Some((KindRef::Robocup(i as u8), variant));
        }
        let digits = base.strip_prefix('p')?;
        if digits.len() != 5 || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        Some((KindRef::Procedural(digits.parse().ok()?), variant))
    }
}

impl fmt::Display for KindRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// The kinds that exist in a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KindSet {
    /// The 13 RoboCup@Work parts: the paper's protocol.
    Robocup,
    /// Procedural kinds `p00000` to `p{count-1}`.
    Procedural { count: u32 },
    /// Both.
    Mixed { count: u32 },
}

impl KindSet {
    /// `robocup`, `procedural` or `mixed`, with `count` procedural kinds.
    pub fn parse(name: &str, count: u32) -> Result<KindSet, DataError> {
        if count == 0 || count > MAX_PROCEDURAL_KINDS {
            return Err(DataError::Invalid(format!(
                "the number of procedural kinds must be 1 to {MAX_PROCEDURAL_KINDS}, not {count}"
            )));
        }
        match name.trim().to_ascii_lowercase().as_str() {
            "robocup" => Ok(KindSet::Robocup),
            "procedural" => Ok(KindSet::Procedural { count }),
            "mixed" => Ok(KindSet::Mixed { count }),
            other => Err(DataError::Invalid(format!(
                "unknown kind set {other:?}: expected robocup, procedural or mixed"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            KindSet::Robocup => "robocup",
            KindSet::Procedural { .. } => "procedural",
            KindSet::Mixed { .. } => "mixed",
        }
    }

    pub fn procedural_count(self) -> u32 {
        match self {
            KindSet::Robocup => 0,
            KindSet::Procedural { count } | KindSet::Mixed { count } => count,
        }
    }

    /// Every kind of the set: RoboCup@Work first in the authors' order, then by id.
    pub fn kinds(self) -> Vec<KindRef> {
        let mut v = Vec::new();
        if matches!(self, KindSet::Robocup | KindSet::Mixed { .. }) {
            v.extend((0..ROBOCUP_CLASSES.len() as u8).map(KindRef::Robocup));
        }
        v.extend((0..self.procedural_count()).map(KindRef::Procedural));
        v
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Item {
    AllRobocup,
    Robocup(u8),
    /// Procedural ids, inclusive.
    Range(u32, u32),
}

/// A list of kinds as typed on a command line: comma-separated RoboCup@Work names (any
/// case), `robocup` for all 13, procedural ids (`p00042` or `42`) and inclusive ranges
/// (`p03700-p03999` or `3700-3999`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KindSpec {
    items: Vec<Item>,
    text: String,
}

fn parse_id(s: &str) -> Option<u32> {
    let d = s.strip_prefix(['p', 'P']).unwrap_or(s);
    if d.is_empty() || d.len() > 6 || !d.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    d.parse().ok()
}

impl FromStr for KindSpec {
    type Err = DataError;

    fn from_str(s: &str) -> Result<KindSpec, DataError> {
        let mut items = Vec::new();
        for raw in s.split(',') {
            let t = raw.trim();
            if t.is_empty() {
                continue;
            }
            if t.eq_ignore_ascii_case("robocup") {
                items.push(Item::AllRobocup);
                continue;
            }
            if let Some(i) = ROBOCUP_CLASSES
                .iter()
                .position(|c| c.eq_ignore_ascii_case(t))
            {
                items.push(Item::Robocup(i as u8));
                continue;
            }
            if let Some(id) = parse_id(t) {
                items.push(Item::Range(id, id));
                continue;
            }
            if let Some((a, b)) = t.split_once('-') {
                if let (Some(a), Some(b)) = (parse_id(a.trim()), parse_id(b.trim())) {
                    if a > b {
                        return Err(DataError::Invalid(format!(
                            "kind range {t:?} runs backwards: write the lower id first"
                        )));
                    }
                    items.push(Item::Range(a, b));
                    continue;
                }
            }
            return Err(DataError::Invalid(format!(
                "unknown kind {t:?}: expected a RoboCup@Work name (Axis, M20, ...), robocup, a \
                 procedural id (p00042 or 42) or a range (p03700-p03999)"
            )));
        }
        if items.is_empty() {
            return Err(DataError::Invalid(
                "the kind list is empty: name kinds like p03700-p03999,Axis,M20".into(),
            ));
        }
        Ok(KindSpec {
            items,
            text: s.trim().to_string(),
        })
    }
}

impl KindSpec {
    pub fn contains(&self, k: KindRef) -> bool {
        self.items.iter().any(|&i| match (i, k) {
            (Item::AllRobocup, KindRef::Robocup(_)) => true,
            (Item::Robocup(a), KindRef::Robocup(b)) => a == b,
            (Item::Range(a, b), KindRef::Procedural(id)) => (a..=b).contains(&id),
            _ => false,
        })
    }

    /// The list as it was typed.
    pub fn as_str(&self) -> &str {
        &self.text
    }
}

impl fmt::Display for KindSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

/// The kinds an episode may draw from, validated: every part of every episode (needles,
/// haystacks, switch needles, hard distractors) is one of `kinds`, and the needle's kind
/// one of `targets`.
#[derive(Debug, Clone, PartialEq)]
pub struct Pool {
    set: KindSet,
    kinds: Vec<KindRef>,
    targets: Vec<KindRef>,
    /// How the pool was asked for, for a dataset's `source`.
    about: String,
}

impl Default for Pool {
    fn default() -> Self {
        Pool::all(KindSet::Procedural {
            count: DEFAULT_PROCEDURAL_KINDS,
        })
    }
}

impl Pool {
    /// Every kind of the set, every one a possible target.
    pub fn all(set: KindSet) -> Pool {
        let kinds = set.kinds();
        Pool {
            set,
            targets: kinds.clone(),
            kinds,
            about: String::new(),
        }
    }

    /// The kinds of `set` that `only` names (all when `None`), less those `holdout` names;
    /// needles only of the kinds `targets` names (all of the pool when `None`). Training
    /// passes the held-out kinds as `holdout`; an evaluation set of unseen kinds passes
    /// them as `only` (every part unseen) or as `targets` (unseen needles among known
    /// distractors, the paper's protocol).
    pub fn new(
        set: KindSet,
        only: Option<&KindSpec>,
        holdout: Option<&KindSpec>,
        targets: Option<&KindSpec>,
    ) -> Result<Pool, DataError> {
        let kinds: Vec<KindRef> = set
            .kinds()
            .into_iter()
            .filter(|&k| only.is_none_or(|s| s.contains(k)))
            .filter(|&k| !holdout.is_some_and(|s| s.contains(k)))
            .collect();
        if kinds.len() < 2 {
            return Err(DataError::Invalid(format!(
                "the kind pool holds {} kind{} of the {} set after the kind lists; episodes need \
                 at least 2 (a target and a distractor)",
                kinds.len(),
                if kinds.len() == 1 { "" } else { "s" },
                set.name()
            )));
        }
        let tk: Vec<KindRef> = match targets {
            Some(t) => kinds.iter().copied().filter(|&k| t.contains(k)).collect(),
            None => kinds.clone(),
        };
        if tk.is_empty() {
            return Err(DataError::Invalid(
                "no target kind is left in the pool: the target list names none of the kinds \
                 that may appear"
                    .into(),
            ));
        }
        let mut about = format!("--kinds {}", set.name());
        if set.procedural_count() > 0 {
            about += &format!(" --procedural-kinds {}", set.procedural_count());
        }
        for (flag, s) in [
            ("--only-kinds", only),
            ("--holdout-kinds", holdout),
            ("--target-kinds", targets),
        ] {
            if let Some(s) = s {
                about += &format!(" {flag} {s}");
            }
        }
        Ok(Pool {
            set,
            kinds,
            targets: tk,
            about,
        })
    }

    pub fn set(&self) -> KindSet {
        self.set
    }

    pub fn kinds(&self) -> &[KindRef] {
        &self.kinds
    }

    pub fn targets(&self) -> &[KindRef] {
        &self.targets
    }

    pub fn contains(&self, k: KindRef) -> bool {
        self.kinds.binary_search(&k).is_ok()
    }

    /// The flags that made this pool, for a dataset's `source`.
    pub fn about(&self) -> &str {
        &self.about
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_names_ids_and_ranges_and_refuse_nonsense() {
        let s: KindSpec = "p03700-p03999, axis ,M20,42".parse().unwrap();
        assert!(s.contains(KindRef::Procedural(3700)));
        assert!(s.contains(KindRef::Procedural(3999)));
        assert!(!s.contains(KindRef::Procedural(4000)));
        assert!(s.contains(KindRef::Procedural(42)));
        assert!(s.contains(KindRef::Robocup(0)));
        assert!(s.contains(KindRef::Robocup(6)));
        assert!(!s.contains(KindRef::Robocup(8)));
        let r: KindSpec = "3700-3999".parse().unwrap();
        assert!(r.contains(KindRef::Procedural(3800)) && !r.contains(KindRef::Robocup(0)));
        let all: KindSpec = "robocup".parse().unwrap();
        assert!((0..13).all(|i| all.contains(KindRef::Robocup(i))));
        for (bad, says) in [
            ("Gear", "unknown kind \"Gear\""),
            ("p5-p2", "runs backwards"),
            ("", "empty"),
            (" , ", "empty"),
            ("p1-", "unknown kind"),
        ] {
            let e = bad.parse::<KindSpec>().unwrap_err().to_string();
            assert!(e.contains(says), "{bad:?}: {e}");
            assert_eq!(e.lines().count(), 1);
        }
    }

    #[test]
    fn class_names_round_trip() {
        for k in [KindRef::Robocup(3), KindRef::Procedural(42)] {
            assert_eq!(KindRef::parse_class(&k.name()), Some((k, 0)));
            assert_eq!(KindRef::parse_class(&k.variant_name(2)), Some((k, 2)));
        }
        assert_eq!(KindRef::Procedural(42).name(), "p00042");
        assert_eq!(KindRef::Procedural(42).variant_name(1), "p00042.v1");
        for bad in ["p42", "Gear", "p00042.v0", "p00042.vx", "x00042"] {
            assert_eq!(KindRef::parse_class(bad), None, "{bad}");
        }
    }

    #[test]
    fn pools_hold_out_restrict_and_complain() {
        let set = KindSet::Mixed { count: 100 };
        let hold: KindSpec = "p00090-p00099,Axis".parse().unwrap();
        let p = Pool::new(set, None, Some(&hold), None).unwrap();
        assert_eq!(p.kinds().len(), 13 + 100 - 11);
        assert!(!p.contains(KindRef::Robocup(0)) && !p.contains(KindRef::Procedural(95)));
        assert!(p.contains(KindRef::Procedural(89)) && p.contains(KindRef::Robocup(1)));
        let only = Pool::new(set, Some(&hold), None, None).unwrap();
        assert_eq!(only.kinds().len(), 11);
        assert!(only.about().contains("--only-kinds p00090-p00099,Axis"));
        let t: KindSpec = "p00095".parse().unwrap();
        let tp = Pool::new(set, None, None, Some(&t)).unwrap();
        assert_eq!(tp.targets(), &[KindRef::Procedural(95)]);
        assert_eq!(tp.kinds().len(), 113);
        let one: KindSpec = "p00001".parse().unwrap();
        let e = Pool::new(set, Some(&one), None, None).unwrap_err();
        assert!(e.to_string().contains("at least 2"), "{e}");
        let e = Pool::new(set, None, Some(&hold), Some(&"Axis".parse().unwrap())).unwrap_err();
        assert!(e.to_string().contains("no target kind"), "{e}");
        assert!(KindSet::parse("lego", 4).is_err());
        assert!(KindSet::parse("mixed", 0).is_err());
        assert_eq!(
            KindSet::parse("Procedural", 7).unwrap(),
            KindSet::Procedural { count: 7 }
        );
        assert_eq!(Pool::all(KindSet::Robocup).kinds().len(), 13);
    }
}
