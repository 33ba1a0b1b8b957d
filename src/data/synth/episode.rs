//! Episodes for one-shot training and evaluation: a target kind, a needle (its own rendering
//! of one part of that kind: another pose, light and table, whole and clear of the edge),
//! and a haystack with 1 or 2 instances of it among distractors, some deliberately hard
//! (another kind in the target's colour; the target's shape in another colour, named
//! `KIND.vK` since it is not the target kind), in a share of episodes every instance in a
//! random colour so that only shape can decide, and in a share no target at all. Optional
//! switch needles, one per other class in the haystack. A pure function of (config, seed,
//! index); owns the episode rules, not the pixels (`scene.rs`) or the kinds (`kinds.rs`,
//! `procedural`).

use serde::{Deserialize, Serialize};

use super::super::DataError;
use super::kinds::{KindRef, KindSet, KindSpec, Pool};
use super::parts::{Part, CLASS_COUNT};
use super::procedural::{self, Material};
use super::scene::{self, Item, Solid};
use super::SynthScene;
use crate::domain::Rng;

/// Salts episode streams, so that episode `i` of seed `s` shares no draws with scene `i`.
const EPISODE_SALT: u64 = 0x0e91_50de_5eed_0001;
const ROBOCUP_VARIANT_SEED: u64 = 0x726f_626f_7661_7269;

/// How episodes are made.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeConfig {
    /// Image size in pixels (clamped to 32..=4096 by 24..=4096); render at the size the
    /// network takes (256x192, or 128x96), never larger and then resized.
    pub width: u32,
    pub height: u32,
    /// Whether to produce depth images.
    pub depth: bool,
    /// The kinds that may appear, and those that may be targets.
    pub pool: Pool,
    /// Parts per haystack, inclusive: targets and distractors together.
    pub parts: (usize, usize),
    /// Share of haystacks without the target kind.
    pub absent_share: f32,
    /// Share of episodes in which every instance gets a random colour.
    pub random_colour_share: f32,
    /// Share of episodes with hard distractors (same colour other shape, same shape other
    /// colour).
    pub hard_share: f32,
    /// Whether to render one needle per other class of the haystack (for the switch
    /// test; training does not need them).
    pub switch_needles: bool,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            width: 256,
            height: 192,
            depth: false,
            pool: Pool::default(),
            parts: (3, 8),
            absent_share: 0.1,
            random_colour_share: 0.2,
            hard_share: 0.5,
            switch_needles: false,
        }
    }
}

/// The most parts a haystack may hold.
pub const MAX_PARTS: usize = 30;

/// The `needle synth --episodes` options as typed, so that the command line only passes
/// strings through and every check and message lives here.
#[derive(Debug, Clone)]
pub struct EpisodeOptions<'a> {
    /// `robocup`, `procedural` or `mixed`.
    pub kinds: &'a str,
    pub procedural_kinds: u32,
    pub only_kinds: Option<&'a str>,
    pub holdout_kinds: Option<&'a str>,
    pub target_kinds: Option<&'a str>,
    /// `MIN-MAX` or `N`.
    pub parts: &'a str,
    pub width: u32,
    pub height: u32,
    pub depth: bool,
    pub absent_share: f32,
    pub random_colour_share: f32,
    pub hard_share: f32,
    pub switch_needles: bool,
}

/// `3-8` or `5` as an inclusive range.
pub fn parse_parts(s: &str) -> Result<(usize, usize), DataError> {
    let bad = || {
        DataError::Invalid(format!(
            "parts per haystack {s:?}: expected MIN-MAX like 3-8, or one number"
        ))
    };
    let (a, b) = match s.trim().split_once('-') {
        Some((a, b)) => (a.trim(), b.trim()),
        None => (s.trim(), s.trim()),
    };
    Ok((a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?))
}

impl EpisodeConfig {
    /// The config the options describe, or one sentence naming the flag that is wrong.
    pub fn from_options(o: &EpisodeOptions<'_>) -> Result<EpisodeConfig, DataError> {
        let flag = |name: &str, e: DataError| DataError::Invalid(format!("--{name}: {e}"));
        let set = KindSet::parse(o.kinds, o.procedural_kinds).map_err(|e| match o.kinds {
            k if ["robocup", "procedural", "mixed"]
                .contains(&k.trim().to_ascii_lowercase().as_str()) =>
            {
                flag("procedural-kinds", e)
            }
            _ => flag("kinds", e),
        })?;
        let spec = |name: &str, s: Option<&str>| -> Result<Option<KindSpec>, DataError> {
            s.map(|s| s.parse::<KindSpec>().map_err(|e| flag(name, e)))
                .transpose()
        };
        let only = spec("only-kinds", o.only_kinds)?;
        let holdout = spec("holdout-kinds", o.holdout_kinds)?;
        let targets = spec("target-kinds", o.target_kinds)?;
        let pool = Pool::new(set, only.as_ref(), holdout.as_ref(), targets.as_ref())?;
        let cfg = EpisodeConfig {
            width: o.width,
            height: o.height,
            depth: o.depth,
            pool,
            parts: parse_parts(o.parts).map_err(|e| flag("parts", e))?,
            absent_share: o.absent_share,
            random_colour_share: o.random_colour_share,
            hard_share: o.hard_share,
            switch_needles: o.switch_needles,
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

impl EpisodeConfig {
    /// The settings' ranges, as one clear sentence when one is off.
    pub fn validate(&self) -> Result<(), DataError> {
        if !(32..=4096).contains(&self.width) || !(24..=4096).contains(&self.height) {
            return Err(DataError::Invalid(format!(
                "the image size must be 32..4096 by 24..4096 pixels, not {}x{}",
                self.width, self.height
            )));
        }
        let (lo, hi) = self.parts;
        if lo == 0 || lo > hi || hi > MAX_PARTS {
            return Err(DataError::Invalid(format!(
                "parts per haystack must be MIN-MAX with 1 <= MIN <= MAX <= {MAX_PARTS}, not {lo}-{hi}"
            )));
        }
        for (name, v) in [
            ("absent share", self.absent_share),
            ("random-colour share", self.random_colour_share),
            ("hard share", self.hard_share),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(DataError::Invalid(format!(
                    "the {name} must be between 0 and 1, not {v}"
                )));
            }
        }
        Ok(())
    }

    fn sanitized(&self) -> EpisodeConfig {
        let share = |v: f32, d: f32| if v.is_finite() { v.clamp(0.0, 1.0) } else { d };
        let lo = self.parts.0.clamp(1, MAX_PARTS);
        EpisodeConfig {
            width: self.width.clamp(32, 4096),
            height: self.height.clamp(24, 4096),
            depth: self.depth,
            pool: self.pool.clone(),
            parts: (lo, self.parts.1.clamp(lo, MAX_PARTS)),
            absent_share: share(self.absent_share, 0.1),
            random_colour_share: share(self.random_colour_share, 0.2),
            hard_share: share(self.hard_share, 0.5),
            switch_needles: self.switch_needles,
        }
    }
}

/// What a haystack object is to the episode's target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// An instance of the target kind.
    Target,
    /// The target's shape in another colour (class `KIND.vK`).
    SameShape,
    /// Another kind drawn in the target's colour.
    SameColour,
    /// Any other part.
    Distractor,
}

/// One episode: a needle, a haystack and what is where.
#[derive(Debug, Clone)]
pub struct Episode {
    pub index: u64,
    /// The target's class name (`Axis`, `p00042`).
    pub target: String,
    /// One part of the target kind, whole and clear of the frame's edge.
    pub needle: SynthScene,
    /// 1 or 2 instances of the target among distractors (none when `absent`); every
    /// object's class, pickup point and instance mask are in the scene.
    pub haystack: SynthScene,
    /// The role of each haystack object, in object order.
    pub roles: Vec<Role>,
    /// One needle per other class of the haystack (empty unless asked for), in the order
    /// the classes first appear among the haystack's objects.
    pub switch_needles: Vec<(String, SynthScene)>,
    pub absent: bool,
    pub random_colour: bool,
}

/// How an instance is coloured.
#[derive(Debug, Clone, Copy)]
enum Paint {
    /// The kind's own materials.
    Own,
    /// The kind's own, with the body in this one.
    Body(Material),
    /// Every material random, the body in this one when given.
    Random(Option<Material>),
}

/// A haystack entry before it is drawn: enough to draw it again as a needle.
#[derive(Debug, Clone, Copy)]
struct Spec {
    kind: KindRef,
    variant: u32,
    paint: Paint,
}

impl Spec {
    fn class(&self) -> String {
        if self.variant > 0 {
            self.kind.variant_name(self.variant)
        } else {
            self.kind.name()
        }
    }

    /// A fresh instance: a RoboCup@Work part draws its own size and resting side.
    fn solid(&self, rng: &mut Rng) -> Solid {
        match self.kind {
            KindRef::Robocup(i) => {
                let part = Part::new(i as usize, rng);
                let paint = match self.paint {
                    Paint::Own => None,
                    Paint::Body(m) => Some(m),
                    Paint::Random(m) => Some(m.unwrap_or_else(|| Material::random(rng))),
                };
                Solid::Robocup { part, paint }
            }
            KindRef::Procedural(id) => {
                let kind = procedural::kind(id);
                let mut palette = kind.palette;
                match self.paint {
                    Paint::Own => {}
                    Paint::Body(m) => palette.main = m,
                    Paint::Random(m) => {
                        palette.main = m.unwrap_or_else(|| Material::random(rng));
                        palette.second = Material::random(rng);
                        palette.deco = Material::random(rng);
                        palette.bright = Material::random(rng);
                        let ink = Material::random(rng);
                        palette.ink = ink.albedo;
                    }
                }
                Solid::Proc {
                    kind: Box::new(kind),
                    palette,
                    tex: rng.next_u64() as u32,
                }
            }
        }
    }
}

/// Material `k` of a kind's shape, the same in every episode.
fn variant_material(kind: KindRef, k: u32) -> Material {
    match kind {
        KindRef::Procedural(id) => procedural::kind(id).variant(k),
        KindRef::Robocup(i) => {
            let class = (i as usize).min(CLASS_COUNT - 1);
            let reference = Solid::Robocup {
                part: Part::new(class, &mut Rng::new(0)),
                paint: None,
            }
            .material();
            let mut rng = Rng::derive(ROBOCUP_VARIANT_SEED, ((i as u64) << 8) | k as u64);
            Material::other_than(&reference, &mut rng)
        }
    }
}

/// A kind of the pool other than those in `not`.
fn other_kind(pool: &Pool, not: &[KindRef], rng: &mut Rng) -> Option<KindRef> {
    let kinds = pool.kinds();
    for _ in 0..32 {
        let k = kinds[rng.below(kinds.len())];
        if !not.contains(&k) {
            return Some(k);
        }
    }
    kinds.iter().copied().find(|k| !not.contains(k))
}

/// Episode `index` of the stream with `seed`: a pure function of (cfg, seed, index).
pub fn render_episode(cfg: &EpisodeConfig, seed: u64, index: u64) -> Episode {
    let cfg = cfg.sanitized();
    let mut rng = Rng::derive(seed ^ EPISODE_SALT, index);
    let pool = &cfg.pool;
    let target = pool.targets()[rng.below(pool.targets().len())];
    let random_colour = rng.chance(cfg.random_colour_share);
    let absent = rng.chance(cfg.absent_share);
    let hard = rng.chance(cfg.hard_share);
    let (lo, hi) = cfg.parts;
    let n = lo + rng.below(hi - lo + 1);
    let n_targets = if absent {
        0
    } else if n >= 3 && rng.chance(0.35) {
        2
    } else {
        1
    };
    // Separate streams per scene, so that switch needles on or off change nothing else.
    let needle_seed = rng.next_u64();
    let hay_seed = rng.next_u64();
    let switch_seed = rng.next_u64();

    let needle_paint = if random_colour {
        Paint::Random(Some(Material::random(&mut rng)))
    } else {
        Paint::Own
    };
    let needle_spec = Spec {
        kind: target,
        variant: 0,
        paint: needle_paint,
    };
    let mut needle_rng = Rng::derive(needle_seed, 0);
    let needle_solid = needle_spec.solid(&mut needle_rng);
    // "The target's colour": the needle's body, which is what the operator shows.
    let target_colour = needle_solid.material();

    let mut specs: Vec<(Spec, Role)> = Vec::with_capacity(n);
    let target_paint = if random_colour {
        Paint::Random(None)
    } else {
        Paint::Own
    };
    for _ in 0..n_targets {
        specs.push((
            Spec {
                kind: target,
                variant: 0,
                paint: target_paint,
            },
            Role::Target,
        ));
    }
    let mut used = vec![target];
    if hard && n > n_targets {
        let free = n - n_targets;
        let same_shape = if random_colour {
            0
        } else if free >= 2 {
            rng.below(2) + usize::from(rng.chance(0.15))
        } else {
            rng.below(2)
        };
        let same_colour = if same_shape == 0 {
            1 + usize::from(free >= 3 && rng.chance(0.35))
        } else {
            usize::from(free > same_shape && rng.chance(0.6))
        };
        for _ in 0..same_shape.min(free) {
            let k = 1 + rng.below(3) as u32;
            specs.push((
                Spec {
                    kind: target,
                    variant: k,
                    paint: Paint::Body(variant_material(target, k)),
                },
                Role::SameShape,
            ));
        }
        for _ in 0..same_colour.min(free - same_shape.min(free)) {
            let Some(k) = other_kind(pool, &used, &mut rng) else {
                break;
            };
            used.push(k);
            let paint = if random_colour {
                Paint::Random(Some(target_colour))
            } else {
                Paint::Body(target_colour)
            };
            specs.push((
                Spec {
                    kind: k,
                    variant: 0,
                    paint,
                },
                Role::SameColour,
            ));
        }
    }
    // The same-colour kinds keep their names; no plain instance of them may share the
    // haystack, so that one class name means one look within an episode.
    let mut plain: Vec<KindRef> = Vec::new();
    while specs.len() < n {
        let kind = if !plain.is_empty() && rng.chance(0.15) {
            plain[rng.below(plain.len())]
        } else {
            match other_kind(pool, &used, &mut rng) {
                Some(k) => k,
                None => break,
            }
        };
        plain.push(kind);
        specs.push((
            Spec {
                kind,
                variant: 0,
                paint: if random_colour {
                    Paint::Random(None)
                } else {
                    Paint::Own
                },
            },
            Role::Distractor,
        ));
    }
    rng.shuffle(&mut specs);

    let mut hay_rng = Rng::derive(hay_seed, 0);
    let items: Vec<Item> = specs
        .iter()
        .map(|(s, _)| Item {
            class: s.class(),
            solid: s.solid(&mut hay_rng),
        })
        .collect();
    let hay = scene::render(
        cfg.width,
        cfg.height,
        cfg.depth,
        &items,
        false,
        &mut hay_rng,
    );
    let roles: Vec<Role> = hay.placed.iter().map(|&i| specs[i].1).collect();

    let needle = scene::render(
        cfg.width,
        cfg.height,
        cfg.depth,
        &[Item {
            class: target.name(),
            solid: needle_solid,
        }],
        true,
        &mut needle_rng,
    );

    let mut switch_needles = Vec::new();
    if cfg.switch_needles {
        let target_name = target.name();
        let mut done: Vec<String> = Vec::new();
        for &i in &hay.placed {
            let spec = specs[i].0;
            let class = spec.class();
            if class == target_name || done.contains(&class) {
                continue;
            }
            let mut r = Rng::derive(switch_seed, done.len() as u64);
            let item = Item {
                class: class.clone(),
                solid: spec.solid(&mut r),
            };
            let s = scene::render(cfg.width, cfg.height, cfg.depth, &[item], true, &mut r);
            done.push(class.clone());
            switch_needles.push((class, s.scene));
        }
    }
    let absent = !roles.contains(&Role::Target);
    Episode {
        index,
        target: target.name(),
        needle: needle.scene,
        haystack: hay.scene,
        roles,
        switch_needles,
        absent,
        random_colour,
    }
}

/// One part of `kind` in its own colours, alone in a randomised scene, whole and clear of
/// the frame's edge: a needle outside any episode (kind galleries, prototypes).
pub fn render_needle(kind: KindRef, width: u32, height: u32, depth: bool, seed: u64) -> SynthScene {
    let mut rng = Rng::derive(seed ^ EPISODE_SALT ^ 0x6e65_6564_6c65, kind_key(kind));
    let spec = Spec {
        kind,
        variant: 0,
        paint: Paint::Own,
    };
    let item = Item {
        class: kind.name(),
        solid: spec.solid(&mut rng),
    };
    scene::render(
        width.clamp(32, 4096),
        height.clamp(24, 4096),
        depth,
        &[item],
        true,
        &mut rng,
    )
    .scene
}

fn kind_key(kind: KindRef) -> u64 {
    match kind {
        KindRef::Robocup(i) => (1 << 40) | i as u64,
        KindRef::Procedural(id) => id as u64,
    }
}
