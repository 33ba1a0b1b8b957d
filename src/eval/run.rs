//! Running a model over a protocol's queries and scoring every answer.
//!
//! For each query: the needle's prototype (computed once per needle image), the haystack's
//! map for it, and the haystack's needle-agnostic map (computed once per haystack: it
//! ignores the needle, so it is the baseline). Every map is scored with the same
//! metrics against the queried kind. The forward passes run in batches of
//! [`EvalOptions::batch`] images. Deterministic: the same protocol, model and options give
//! the same report.
//!
//! The model is a [`Segmenter`]: `infer::Model` implements it, and so do the tests' doubles.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use super::controls::{self, ControlFigure};
use super::protocol::{Mode, Protocol, QueryKind};
use super::scenes::{EvalData, EvalScene};
use super::EvalError;
use crate::domain::geometry::{target_mask, Map};
use crate::domain::metrics::{
    self, code_decision, hard_iou, mean, paper_decision, pickup_success, px_at_256, px_to_cm,
    ratio, soft_iou, ClassMask, ClassScores, Confusion, Retrieval, SwitchTally,
};
use crate::domain::{ClassId, ClassTable};
use crate::infer::{Input, InputSpec, MapAndPoint, Model, Prototype};

/// What the evaluation needs of a model: `infer`'s steps, batched, on its scenes.
pub trait Segmenter {
    /// The prototype of each needle scene.
    fn prototypes(&self, needles: &[&EvalScene]) -> Result<Vec<Prototype>, EvalError>;
    /// The belief map (values in 0..1, at the scene's size) of each haystack for the
    /// prototype at the same position.
    fn maps(
        &self,
        haystacks: &[&EvalScene],
        prototypes: &[&Prototype],
    ) -> Result<Vec<Map>, EvalError>;
    /// The needle-agnostic map of each haystack (the baseline control).
    fn baselines(&self, haystacks: &[&EvalScene]) -> Result<Vec<Map>, EvalError>;
    /// [`Segmenter::maps`] and, where the method decides its best point itself (the compare
    /// method's best candidate), that point in network pixels; `None` reads it off the map.
    fn answers(
        &self,
        haystacks: &[&EvalScene],
        prototypes: &[&Prototype],
    ) -> Result<Vec<MapAndPoint>, EvalError> {
        Ok(self
            .maps(haystacks, prototypes)?
            .into_iter()
            .map(|m| (m, None))
            .collect())
    }
    /// The class-agnostic candidate parts of each scene (network pixels), best first: what
    /// the no-learning matcher ranks. By default the baseline map's regions.
    fn candidates(&self, scenes: &[&EvalScene]) -> Result<Vec<Vec<(f32, f32)>>, EvalError> {
        Ok(self
            .baselines(scenes)?
            .iter()
            .map(|m| {
                crate::infer::instances::regions(m, crate::infer::MATCH_THRESHOLD)
                    .into_iter()
                    .map(|r| (r.x, r.y))
                    .collect()
            })
            .collect())
    }
    /// The prototype's match score of the discs at `points` of one haystack (the oracle
    /// candidates: the true parts); `None` where the method has no candidates to score.
    fn oracle_scores(
        &self,
        _haystack: &EvalScene,
        _points: &[(f32, f32)],
        _prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        Ok(None)
    }
    /// The prototype of a needle cut from `scene` itself around `at` (network pixels): the
    /// same-instance upper bound; `None` where the method cannot take one.
    fn prototype_at(
        &self,
        _scene: &EvalScene,
        _at: (f32, f32),
    ) -> Result<Option<Prototype>, EvalError> {
        Ok(None)
    }
}

fn inputs<'a>(scenes: &[&'a EvalScene]) -> Vec<&'a Input> {
    scenes.iter().map(|s| &s.input).collect()
}

impl Segmenter for Model {
    fn prototypes(&self, needles: &[&EvalScene]) -> Result<Vec<Prototype>, EvalError> {
        Ok(Model::prototypes(self, &inputs(needles))?)
    }

    fn maps(
        &self,
        haystacks: &[&EvalScene],
        prototypes: &[&Prototype],
    ) -> Result<Vec<Map>, EvalError> {
        Ok(Model::maps(self, &inputs(haystacks), prototypes)?)
    }

    fn baselines(&self, haystacks: &[&EvalScene]) -> Result<Vec<Map>, EvalError> {
        Ok(Model::baselines(self, &inputs(haystacks))?)
    }

    fn answers(
        &self,
        haystacks: &[&EvalScene],
        prototypes: &[&Prototype],
    ) -> Result<Vec<MapAndPoint>, EvalError> {
        Ok(Model::maps_and_points(
            self,
            &inputs(haystacks),
            prototypes,
        )?)
    }

    fn candidates(&self, scenes: &[&EvalScene]) -> Result<Vec<Vec<(f32, f32)>>, EvalError> {
        Ok(Model::candidates(self, &inputs(scenes))?)
    }

    fn oracle_scores(
        &self,
        haystack: &EvalScene,
        points: &[(f32, f32)],
        prototype: &Prototype,
    ) -> Result<Option<Vec<f32>>, EvalError> {
        Ok(Model::score_points(
            self,
            &haystack.input,
            points,
            prototype,
        )?)
    }

    fn prototype_at(
        &self,
        scene: &EvalScene,
        at: (f32, f32),
    ) -> Result<Option<Prototype>, EvalError> {
        // The scene's own pixels at network resolution, and a box of one label circle
        // around the point: the needle is the same part, seen the same way.
        if self.needs_depth() {
            return Ok(None);
        }
        let Some(rgb) =
            image::RgbImage::from_raw(scene.width as u32, scene.height as u32, scene.rgb.clone())
        else {
            return Ok(None);
        };
        let frame = crate::data::Frame { rgb, depth: None };
        let r = crate::domain::Circle::default_radius(scene.width as u32);
        let (x0, y0) = ((at.0 - r).max(0.0), (at.1 - r).max(0.0));
        let (x1, y1) = (
            (at.0 + r).min(scene.width as f32),
            (at.1 + r).min(scene.height as f32),
        );
        if x1 - x0 < 1.0 || y1 - y0 < 1.0 {
            return Ok(None);
        }
        let part = crate::infer::CropBox {
            x: x0 as u32,
            y: y0 as u32,
            width: ((x1 - x0) as u32).max(1),
            height: ((y1 - y0) as u32).max(1),
        };
        Ok(Some(Model::prototype(self, &frame, Some(&part))?))
    }
}

/// Settings of one evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    /// Images per forward pass.
    pub batch: usize,
    /// The hard IoU's and the instances' threshold.
    pub threshold: f32,
    /// How many example panels to keep (maps of the first queries).
    pub examples: usize,
    /// Whether to run the controls of `controls.rs` (needle shuffle, the no-learning
    /// matcher, oracle candidates, same instance): about three times the passes, so
    /// learning curves during training leave them out.
    #[serde(default = "yes")]
    pub controls: bool,
}

fn yes() -> bool {
    true
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            batch: 8,
            threshold: 0.5,
            examples: 6,
            controls: true,
        }
    }
}

/// The scores of one map against one query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapScore {
    /// The paper's decision: the class whose mask the map overlaps best (null: a tie or an
    /// empty map).
    pub predicted: Option<String>,
    pub correct: bool,
    /// The code's decision: the class of the pickup point nearest to the map's centroid.
    pub predicted_code: Option<String>,
    pub correct_code: bool,
    /// Against the queried kind's circles.
    pub soft_iou: f64,
    pub hard_iou: f64,
    /// Against the queried kind's true instance masks (where the data has them).
    pub soft_iou_mask: Option<f64>,
    pub hard_iou_mask: Option<f64>,
    /// The map's weighted centroid (network pixels).
    pub pickup: Option<[f32; 2]>,
    /// Distance from the centroid to the nearest pickup point of the queried kind.
    pub pickup_px: Option<f64>,
    /// The same in the source image's pixels.
    pub pickup_px_image: Option<f64>,
    pub pickup_cm: Option<f64>,
    /// The best point (network pixels): the top instance's pickup point, else the argmax.
    pub best_point: Option<[f32; 2]>,
    /// The best point lies inside a circle of the queried kind.
    pub point_hit: bool,
    #[serde(skip)]
    pub predicted_id: Option<ClassId>,
}

fn no_class() -> ClassId {
    ClassId(u32::MAX)
}

/// One query and the scores of its gated map and of the haystack's ungated map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryResult {
    pub needle: String,
    pub haystack: String,
    pub class: String,
    pub kind: QueryKind,
    pub gated: MapScore,
    /// The needle-agnostic baseline: the same scores from the ungated map.
    pub ungated: MapScore,
    #[serde(skip, default = "no_class")]
    pub class_id: ClassId,
    #[serde(skip)]
    pub haystack_index: usize,
}

/// Precision and recall of one class, by name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassRow {
    pub class: String,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub support: u64,
}

/// The metrics of one group of queries (the held-out kinds, or the known kinds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupMetrics {
    pub queries: usize,
    /// The paper's accuracy (gated map).
    pub accuracy: Option<f64>,
    /// The code's nearest-point accuracy.
    pub accuracy_code: Option<f64>,
    /// The same two from the ungated map: the needle-agnostic baseline.
    pub baseline_accuracy: Option<f64>,
    pub baseline_accuracy_code: Option<f64>,
    /// accuracy − baseline_accuracy: the one-shot ability.
    pub gap: Option<f64>,
    /// The 95 % (Wilson) intervals of accuracy and baseline_accuracy.
    #[serde(default)]
    pub accuracy_ci95: Option<[f64; 2]>,
    #[serde(default)]
    pub baseline_ci95: Option<[f64; 2]>,
    pub soft_iou: Option<f64>,
    pub hard_iou: Option<f64>,
    pub baseline_soft_iou: Option<f64>,
    pub soft_iou_mask: Option<f64>,
    pub hard_iou_mask: Option<f64>,
    pub mask_queries: usize,
    pub pickup_px: Option<f64>,
    pub pickup_px_image: Option<f64>,
    pub pickup_cm: Option<f64>,
    /// Mean pickup error in cm over the correctly classified queries.
    pub pickup_cm_correct: Option<f64>,
    pub pickup_success: Option<f64>,
    /// Share of queries whose best point lands on the queried kind (gated, ungated).
    pub point_hit: Option<f64>,
    pub baseline_point_hit: Option<f64>,
    /// The paper's Table 1 layout (rows: needle class; columns: predicted, then none).
    pub confusion: Confusion,
    pub per_class: Vec<ClassRow>,
}

/// The switch test: every evaluation haystack queried once per part kind it contains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SwitchReport {
    /// Best point of the gated map on the queried kind.
    pub gated: SwitchTally,
    pub share: Option<f64>,
    /// The ungated map's best point on the queried kind (it cannot follow the needle).
    pub ungated: SwitchTally,
    pub baseline_share: Option<f64>,
    /// The gated share over the held-out kinds' queries alone, and the known kinds'.
    pub held_out_share: Option<f64>,
    pub known_share: Option<f64>,
    /// Haystacks where every query landed on its kind.
    pub all_hit_share: Option<f64>,
}

/// The needle-absent episodes: a right answer finds no part (no belief above the threshold).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AbsentReport {
    pub episodes: usize,
    /// Episodes where the method found nothing.
    pub rejected: usize,
    pub share: Option<f64>,
    pub ci95: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RetrievalReport {
    /// Queries are the needles of held-out kinds (null without hold-out).
    pub held_out: Option<Retrieval>,
    /// Queries are all the needles.
    pub all: Retrieval,
    pub needles: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Counts {
    pub queries: usize,
    pub held_out_queries: usize,
    pub known_queries: usize,
    pub haystacks: usize,
    pub haystacks_available: usize,
    pub needles: usize,
    /// Kinds in evaluation haystacks that had no needle to ask with.
    pub skipped_kinds: usize,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalSettings {
    /// The model evaluated (store id and file, or a path).
    pub model: String,
    /// The data evaluated on.
    pub data: String,
    pub mode: String,
    pub holdout: Vec<String>,
    pub seed: u64,
    pub threshold: f32,
    pub batch: usize,
    pub max_queries: Option<usize>,
    pub preset: String,
    pub channels: String,
    pub input: [usize; 2],
}

/// Everything an evaluation measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub settings: EvalSettings,
    pub counts: Counts,
    /// The held-out kinds' queries (the one-shot figures); null without hold-out.
    pub one_shot: Option<GroupMetrics>,
    /// The known kinds' queries in the same haystacks (with hold-out), or all the queries
    /// of the re-training split.
    pub known: Option<GroupMetrics>,
    pub switch: SwitchReport,
    pub retrieval: RetrievalReport,
    /// The controls beside the accuracy (`controls.rs`): each with its query count and
    /// 95 % interval, per query group; a control the method cannot run is absent.
    #[serde(default)]
    pub controls: Vec<ControlFigure>,
    /// The 95 % interval of the switch test's share.
    #[serde(default)]
    pub switch_ci95: Option<[f64; 2]>,
    /// Episodes whose haystack lacks the needle's kind (episode data only): how often the
    /// method found nothing there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub absent: Option<AbsentReport>,
    /// What every metric means.
    pub definitions: BTreeMap<String, String>,
    pub queries: Vec<QueryResult>,
}

impl EvalReport {
    /// The group the headline figures come from: one-shot with hold-out, else known.
    pub fn main(&self) -> Option<&GroupMetrics> {
        self.one_shot.as_ref().or(self.known.as_ref())
    }

    /// The few numbers a learning curve plots (what `needle train --eval-every` records):
    /// `accuracy`, `iou` (mean soft IoU vs circles), `hard_iou`, `baseline_accuracy`,
    /// `switch`, `known_accuracy`, `pickup_success`, `queries`.
    pub fn summary(&self) -> serde_json::Value {
        let m = self.main();
        serde_json::json!({
            "accuracy": m.and_then(|g| g.accuracy),
            "accuracy_ci95": m.and_then(|g| g.accuracy_ci95),
            "accuracy_code": m.and_then(|g| g.accuracy_code),
            "iou": m.and_then(|g| g.soft_iou),
            "hard_iou": m.and_then(|g| g.hard_iou),
            "baseline_accuracy": m.and_then(|g| g.baseline_accuracy),
            "switch": self.switch.share,
            "known_accuracy": self.known.as_ref().and_then(|g| g.accuracy),
            "pickup_success": m.and_then(|g| g.pickup_success),
            "queries": self.counts.queries,
        })
    }
}

/// The definitions written into every report.
pub fn definitions() -> BTreeMap<String, String> {
    [
        ("accuracy", "The paper's accuracy: a query is correct when the soft IoU of the gated belief map with the queried kind's mask (the union of its circles in the haystack) is higher than with every other object's mask (each other part's visible circle). A tie between classes, or an empty map, is not correct."),
        ("accuracy_code", "The original code's accuracy: the predicted class is the class of the ground-truth pickup point nearest to the map's belief-weighted centroid; an exact tie or an empty map is not correct."),
        ("baseline_accuracy", "The needle-agnostic baseline: the same accuracy computed from the haystack's ungated map (all filters on), which does not depend on the needle. The one-shot ability is the gap between accuracy and this baseline."),
        ("soft_iou", "Soft IoU of the gated map p with the queried kind's circle mask t: sum(p*t) / sum(p + t - p*t); 0 when both are empty. The paper's 'IoU 0.45' is read as this value."),
        ("hard_iou", "IoU after thresholding the map at the threshold (strictly above), against the same circle mask."),
        ("soft_iou_mask", "Soft and hard IoU against the queried kind's true instance masks (pixels the data labels as those parts), where the data has masks."),
        ("pickup_px", "Distance from the gated map's weighted centroid to the nearest pickup point of the queried kind, in network pixels (pickup_px_image: in the source image's pixels)."),
        ("pickup_cm", "The pickup error in cm: depth_cm * tan(d * 0.00477238), d in pixels of a 256-wide image, where the part's depth is known; else the code's linear fit 0.1927323 * d - 0.114962, clamped at 0."),
        ("pickup_success", "Estimated pickup success: the mean over the correctly classified queries of 1 / (1 + c^2), c the pickup error in cm."),
        ("point_hit", "Share of queries whose best point lands inside a circle of the queried kind. The best point is the pickup point of the top instance of the map (regions above the threshold, see needle segment), or the map's maximum when there is no instance."),
        ("switch", "The switch test: every evaluation haystack is queried once per part kind it contains, each time with a needle of that kind; the share of those queries whose best point lands on the queried kind (gated). Its baseline is the same share from the ungated map, which cannot follow the needle."),
        ("retrieval", "Needle-vector retrieval: for each needle (of a held-out kind, or any), whether the nearest other needle vector of the evaluation (highest cosine) is of the same kind; chance = the mean share of same-kind vectors among the others."),
        ("needle_shuffle", "Control: every query asked again with a needle of another kind (drawn by a generator seeded with the query), scored against the queried kind. A model that follows the needle falls to about its needle-agnostic baseline; one that ignores it does not move."),
        ("histogram_matcher", "Control, no learning: the method's own class-agnostic candidates (the compare method's centre peaks; the paper's network: the regions of its ungated map) ranked by the intersection of each candidate disc's colour histogram (4x4x4 bins of the pixels unlike the disc's surrounding ring) with the needle part's, times min/max of the two foreground areas; the best candidate's disc is the map. The floor a learned comparison must clear."),
        ("oracle_candidates", "Control: the true parts (their label circles) as the candidates, scored by the method's own comparison; separates proposal errors from matching errors. Only for methods that score candidates (compare)."),
        ("same_instance", "Control, an upper bound: the needle cut from the haystack itself (a box of one label circle around the asked-for part), then the query as usual."),
        ("ci95", "The 95 % interval of a share (Wilson score interval) over the queries it counts."),
        ("confusion", "Rows: the needle's (queried) class; columns: the class predicted by the paper's rule, and a last column for no prediction. precision = M[c,c] / column sum, recall = M[c,c] / row sum; null where the sum is 0."),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

/// One kept example: the pictures of a query (for the report's panels).
#[derive(Debug, Clone)]
pub struct Example {
    /// Index into `EvalReport::queries`.
    pub query: usize,
    pub needle_rgb: Vec<u8>,
    pub needle_size: (usize, usize),
    pub haystack_rgb: Vec<u8>,
    pub truth: Map,
    pub map: Map,
}

pub struct EvalOutcome {
    pub report: EvalReport,
    pub examples: Vec<Example>,
}

/// Scores one map of `hay` against the queried `class`. `point` is the method's own best
/// point (network pixels) where it decides one (the compare method's best candidate): it
/// is then the pickup point and the best point; otherwise both are read off the map (its
/// weighted centroid, and its top region).
pub fn score_map(
    map: &Map,
    hay: &EvalScene,
    class: ClassId,
    threshold: f32,
    classes: &ClassTable,
    point: Option<(f32, f32)>,
) -> MapScore {
    let (w, h) = (hay.width, hay.height);
    let name = |c: ClassId| classes.name(c).map(str::to_string);
    let target = target_mask(&hay.circles, w, h, |c| c == class);
    // Each other object's visible circle: the pixels where it is the last circle drawn.
    let mut owner: Vec<Option<usize>> = vec![None; w * h];
    for (k, c) in hay.circles.iter().enumerate() {
        let m = crate::domain::geometry::disk_mask(c, w, h);
        for (o, v) in owner.iter_mut().zip(&m.data) {
            if *v > 0.0 {
                *o = Some(k);
            }
        }
    }
    let others: Vec<(ClassId, Vec<f32>)> = hay
        .circles
        .iter()
        .enumerate()
        .filter(|(_, c)| c.class != class)
        .map(|(k, c)| {
            let m = owner.iter().map(|o| (*o == Some(k)) as u8 as f32).collect();
            (c.class, m)
        })
        .collect();
    let mut cands = Vec::with_capacity(others.len() + 1);
    if target.data.iter().any(|&v| v > 0.0) {
        cands.push(ClassMask {
            class,
            mask: &target.data,
        });
    }
    cands.extend(others.iter().map(|(c, m)| ClassMask { class: *c, mask: m }));
    let paper = paper_decision(&map.data, &cands, class);
    let points: Vec<(ClassId, f32, f32)> =
        hay.circles.iter().map(|c| (c.class, c.x, c.y)).collect();
    let code = code_decision(map, &points, class);

    let (soft_iou_mask, hard_iou_mask) = match &hay.instances {
        Some(inst) if inst.len() == w * h => {
            let m: Vec<f32> = inst
                .iter()
                .map(|&k| {
                    let hit = k > 0
                        && hay
                            .circles
                            .get(k as usize - 1)
                            .is_some_and(|c| c.class == class);
                    hit as u8 as f32
                })
                .collect();
            (
                Some(soft_iou(&map.data, &m)),
                Some(hard_iou(&map.data, &m, threshold)),
            )
        }
        _ => (None, None),
    };

    let centroid = point.or_else(|| metrics::weighted_centroid(map));
    let mine: Vec<(usize, &crate::domain::Circle)> = hay
        .circles
        .iter()
        .enumerate()
        .filter(|(_, c)| c.class == class)
        .collect();
    let (mut pickup_px, mut pickup_px_image, mut pickup_cm) = (None, None, None);
    if let Some((cx, cy)) = centroid {
        let nearest = mine
            .iter()
            .map(|(k, c)| (*k, metrics::dist((cx, cy), (c.x, c.y))))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((k, d)) = nearest {
            pickup_px = Some(d);
            let (sx, sy) = hay.scale;
            let c = &hay.circles[k];
            if sx > 0.0 && sy > 0.0 {
                pickup_px_image = Some(metrics::dist((cx / sx, cy / sy), (c.x / sx, c.y / sy)));
            }
            let depth = hay.depth_cm.get(k).copied().flatten().map(|v| v as f64);
            pickup_cm = Some(px_to_cm(px_at_256(d, w), depth));
        }
    }
    let best = point.or_else(|| best_point(map, threshold));
    let point_hit = best.is_some_and(|(x, y)| mine.iter().any(|(_, c)| c.contains(x, y)));
    MapScore {
        predicted: paper.predicted.and_then(name),
        correct: paper.correct,
        predicted_code: code.predicted.and_then(name),
        correct_code: code.correct,
        soft_iou: soft_iou(&map.data, &target.data),
        hard_iou: hard_iou(&map.data, &target.data, threshold),
        soft_iou_mask,
        hard_iou_mask,
        pickup: centroid.map(|(x, y)| [x, y]),
        pickup_px,
        pickup_px_image,
        pickup_cm,
        best_point: best.map(|(x, y)| [x, y]),
        point_hit,
        predicted_id: paper.predicted,
    }
}

/// The best point of a map: the top instance's pickup point (`infer::instances::regions`:
/// the threshold, the default speck size), else the maximum; `None` for an empty map.
pub fn best_point(map: &Map, threshold: f32) -> Option<(f32, f32)> {
    crate::infer::instances::regions(map, threshold)
        .first()
        .map(|i| (i.x, i.y))
        .or_else(|| metrics::argmax(map))
}

fn group(results: &[&QueryResult], classes: &ClassTable) -> Option<GroupMetrics> {
    if results.is_empty() {
        return None;
    }
    let n = results.len() as u64;
    let count = |f: &dyn Fn(&QueryResult) -> bool| results.iter().filter(|r| f(r)).count() as u64;
    let mut confusion = Confusion::new(classes.len());
    for r in results {
        confusion.add(r.class_id, r.gated.predicted_id);
    }
    let per_class = confusion
        .scores()
        .into_iter()
        .filter(|s: &ClassScores| {
            s.support > 0 || confusion.matrix.iter().any(|row| row[s.class.index()] > 0)
        })
        .map(|s| ClassRow {
            class: classes.name(s.class).unwrap_or("?").to_string(),
            precision: s.precision,
            recall: s.recall,
            support: s.support,
        })
        .collect();
    let accuracy = ratio(count(&|r| r.gated.correct), n);
    let baseline = ratio(count(&|r| r.ungated.correct), n);
    let correct_cm: Vec<f64> = results
        .iter()
        .filter(|r| r.gated.correct)
        .filter_map(|r| r.gated.pickup_cm)
        .collect();
    let masked: Vec<&&QueryResult> = results
        .iter()
        .filter(|r| r.gated.soft_iou_mask.is_some())
        .collect();
    Some(GroupMetrics {
        queries: results.len(),
        accuracy,
        accuracy_code: ratio(count(&|r| r.gated.correct_code), n),
        baseline_accuracy: baseline,
        baseline_accuracy_code: ratio(count(&|r| r.ungated.correct_code), n),
        gap: accuracy.zip(baseline).map(|(a, b)| a - b),
        accuracy_ci95: controls::wilson(count(&|r| r.gated.correct) as usize, n as usize),
        baseline_ci95: controls::wilson(count(&|r| r.ungated.correct) as usize, n as usize),
        soft_iou: mean(results.iter().map(|r| r.gated.soft_iou)),
        hard_iou: mean(results.iter().map(|r| r.gated.hard_iou)),
        baseline_soft_iou: mean(results.iter().map(|r| r.ungated.soft_iou)),
        soft_iou_mask: mean(masked.iter().filter_map(|r| r.gated.soft_iou_mask)),
        hard_iou_mask: mean(masked.iter().filter_map(|r| r.gated.hard_iou_mask)),
        mask_queries: masked.len(),
        pickup_px: mean(results.iter().filter_map(|r| r.gated.pickup_px)),
        pickup_px_image: mean(results.iter().filter_map(|r| r.gated.pickup_px_image)),
        pickup_cm: mean(results.iter().filter_map(|r| r.gated.pickup_cm)),
        pickup_cm_correct: mean(correct_cm.iter().copied()),
        pickup_success: pickup_success(&correct_cm),
        point_hit: ratio(count(&|r| r.gated.point_hit), n),
        baseline_point_hit: ratio(count(&|r| r.ungated.point_hit), n),
        confusion,
        per_class,
    })
}

fn switch(results: &[QueryResult]) -> SwitchReport {
    let mut by_hay: BTreeMap<usize, Vec<&QueryResult>> = BTreeMap::new();
    for r in results {
        by_hay.entry(r.haystack_index).or_default().push(r);
    }
    let (mut gated, mut ungated) = (SwitchTally::default(), SwitchTally::default());
    let (mut held, mut known) = (SwitchTally::default(), SwitchTally::default());
    for qs in by_hay.values() {
        gated.add_haystack(&qs.iter().map(|r| r.gated.point_hit).collect::<Vec<_>>());
        ungated.add_haystack(&qs.iter().map(|r| r.ungated.point_hit).collect::<Vec<_>>());
        let of = |k: QueryKind| {
            qs.iter()
                .filter(|r| r.kind == k)
                .map(|r| r.gated.point_hit)
                .collect::<Vec<_>>()
        };
        held.add_haystack(&of(QueryKind::HeldOut));
        known.add_haystack(&of(QueryKind::Known));
    }
    SwitchReport {
        share: gated.share(),
        baseline_share: ungated.share(),
        held_out_share: held.share(),
        known_share: known.share(),
        all_hit_share: gated.all_hit_share(),
        gated,
        ungated,
    }
}

/// Runs `model` over the protocol's queries. `scenes` must hold every scene of
/// [`Protocol::scenes`] (see [`EvalData::load`]).
pub fn evaluate(
    model: &dyn Segmenter,
    scenes: &BTreeMap<usize, EvalScene>,
    protocol: &Protocol,
    classes: &ClassTable,
    opts: &EvalOptions,
) -> Result<EvalOutcome, EvalError> {
    let get = |i: usize| {
        scenes
            .get(&i)
            .ok_or_else(|| EvalError::Data(format!("scene {i} of the protocol was not loaded")))
    };
    let bs = opts.batch.max(1);
    // Prototypes, once per needle image.
    let mut prototypes: HashMap<usize, Prototype> = HashMap::new();
    for chunk in protocol.needles.chunks(bs) {
        let batch: Vec<&EvalScene> = chunk.iter().map(|&i| get(i)).collect::<Result<_, _>>()?;
        let ps = model.prototypes(&batch)?;
        if ps.len() != chunk.len() {
            return Err(EvalError::Model(
                "the needle pass returned the wrong count".into(),
            ));
        }
        prototypes.extend(chunk.iter().copied().zip(ps));
    }
    // Needle-agnostic maps, once per haystack.
    let mut ungated: HashMap<usize, Map> = HashMap::new();
    for chunk in protocol.haystacks.chunks(bs) {
        let batch: Vec<&EvalScene> = chunk.iter().map(|&i| get(i)).collect::<Result<_, _>>()?;
        let ms = model.baselines(&batch)?;
        if ms.len() != chunk.len() {
            return Err(EvalError::Model(
                "the haystack pass returned the wrong count".into(),
            ));
        }
        ungated.extend(chunk.iter().copied().zip(ms));
    }
    // Gated maps, scored as they come.
    let mut results = Vec::with_capacity(protocol.queries.len());
    let mut kept: Vec<(usize, Map)> = Vec::new();
    let keep_limit = (opts.examples * 6).max(opts.examples);
    for chunk in protocol.queries.chunks(bs) {
        let batch: Vec<&EvalScene> = chunk
            .iter()
            .map(|q| get(q.haystack))
            .collect::<Result<_, _>>()?;
        let protos: Vec<&Prototype> = chunk
            .iter()
            .map(|q| {
                prototypes
                    .get(&q.needle)
                    .ok_or_else(|| EvalError::Data(format!("needle {} has no prototype", q.needle)))
            })
            .collect::<Result<_, _>>()?;
        let maps = model.answers(&batch, &protos)?;
        if maps.len() != chunk.len() {
            return Err(EvalError::Model(
                "the gated pass returned the wrong count".into(),
            ));
        }
        for (q, (map, point)) in chunk.iter().zip(maps) {
            let hay = get(q.haystack)?;
            let needle = get(q.needle)?;
            let base = &ungated[&q.haystack];
            let r = QueryResult {
                needle: needle.id.clone(),
                haystack: hay.id.clone(),
                class: classes.name(q.class).unwrap_or("?").to_string(),
                kind: q.kind,
                gated: score_map(&map, hay, q.class, opts.threshold, classes, point),
                ungated: score_map(base, hay, q.class, opts.threshold, classes, None),
                class_id: q.class,
                haystack_index: q.haystack,
            };
            if kept.len() < keep_limit {
                kept.push((results.len(), map));
            }
            results.push(r);
        }
    }

    let absent = if protocol.absent.is_empty() {
        None
    } else {
        let mut rejected = 0;
        for chunk in protocol.absent.chunks(bs) {
            let hays: Vec<&EvalScene> = chunk
                .iter()
                .map(|&(_, h)| get(h))
                .collect::<Result<_, _>>()?;
            let protos: Vec<&Prototype> = chunk
                .iter()
                .map(|(n, _)| {
                    prototypes
                        .get(n)
                        .ok_or_else(|| EvalError::Data(format!("needle {n} has no prototype")))
                })
                .collect::<Result<_, _>>()?;
            for (map, _) in model.answers(&hays, &protos)? {
                let found = map.data.iter().any(|&v| v > opts.threshold);
                rejected += !found as usize;
            }
        }
        let n = protocol.absent.len();
        Some(AbsentReport {
            episodes: n,
            rejected,
            share: Some(rejected as f64 / n as f64),
            ci95: controls::wilson(rejected, n),
        })
    };
    let control_figures = if opts.controls {
        run_controls(model, &get, protocol, &prototypes, &results, classes, opts)?
    } else {
        Vec::new()
    };
    let held: Vec<&QueryResult> = results
        .iter()
        .filter(|r| r.kind == QueryKind::HeldOut)
        .collect();
    let known: Vec<&QueryResult> = results
        .iter()
        .filter(|r| r.kind == QueryKind::Known)
        .collect();
    // The needle-vector retrieval: each prototype as one vector.
    let pool: Vec<Vec<f32>> = protocol
        .needles
        .iter()
        .map(|i| Ok(prototypes[i].vector()?))
        .collect::<Result<_, EvalError>>()?;
    let kinds: Vec<ClassId> = protocol
        .needles
        .iter()
        .map(|&i| {
            get(i).map(|s| {
                s.circles
                    .first()
                    .map(|c| c.class)
                    .unwrap_or(ClassId(u32::MAX))
            })
        })
        .collect::<Result<_, _>>()?;
    let retrieval = RetrievalReport {
        held_out: (protocol.mode == Mode::Holdout)
            .then(|| metrics::retrieval(&pool, &kinds, |c| protocol.holdout.contains(&c))),
        all: metrics::retrieval(&pool, &kinds, |_| true),
        needles: pool.len(),
    };
    let examples = pick_examples(&kept, &results, opts.examples)
        .into_iter()
        .map(|(qi, map)| {
            let q = &protocol.queries[qi];
            let hay = get(q.haystack)?;
            let needle = get(q.needle)?;
            Ok(Example {
                query: qi,
                needle_rgb: needle.rgb.clone(),
                needle_size: (needle.width, needle.height),
                haystack_rgb: hay.rgb.clone(),
                truth: target_mask(&hay.circles, hay.width, hay.height, |c| c == q.class),
                map: map.clone(),
            })
        })
        .collect::<Result<Vec<_>, EvalError>>()?;
    let (w, h) = scenes
        .values()
        .next()
        .map(|s| (s.width, s.height))
        .unwrap_or((0, 0));
    let report = EvalReport {
        settings: EvalSettings {
            mode: match protocol.mode {
                Mode::Holdout => "holdout".into(),
                Mode::Split => "split".into(),
                Mode::Episodes => "episodes".into(),
            },
            holdout: protocol
                .holdout
                .iter()
                .map(|c| classes.name(*c).unwrap_or("?").to_string())
                .collect(),
            seed: protocol.seed,
            threshold: opts.threshold,
            batch: bs,
            input: [w, h],
            ..Default::default()
        },
        counts: Counts {
            queries: results.len(),
            held_out_queries: held.len(),
            known_queries: known.len(),
            haystacks: protocol.haystacks.len(),
            haystacks_available: protocol.haystacks_available,
            needles: protocol.needles.len(),
            skipped_kinds: protocol.skipped,
        },
        one_shot: group(&held, classes),
        known: group(&known, classes),
        switch_ci95: {
            let sw = switch(&results);
            controls::wilson(sw.gated.hits as usize, sw.gated.queries as usize)
        },
        switch: switch(&results),
        controls: control_figures,
        absent,
        retrieval,
        definitions: definitions(),
        queries: results,
    };
    Ok(EvalOutcome { report, examples })
}

/// The controls of `controls.rs` over the protocol's queries, per query group (held-out
/// and known kinds). Each control's map is scored exactly as the method's own, against the
/// queried kind.
fn run_controls<'a>(
    model: &dyn Segmenter,
    get: &dyn Fn(usize) -> Result<&'a EvalScene, EvalError>,
    protocol: &Protocol,
    prototypes: &HashMap<usize, Prototype>,
    results: &[QueryResult],
    classes: &ClassTable,
    opts: &EvalOptions,
) -> Result<Vec<ControlFigure>, EvalError> {
    let bs = opts.batch.max(1);
    let queries = &protocol.queries;
    let disc = |scene: &EvalScene, (x, y): (f32, f32)| -> Map {
        let r = crate::domain::Circle::default_radius(scene.width as u32);
        crate::infer::compare::paint(&[(x, y, 1.0)], r, scene.width, scene.height)
    };
    let score = |qi: usize, map: &Map, point: Option<(f32, f32)>| -> Result<MapScore, EvalError> {
        let q = &queries[qi];
        Ok(score_map(
            map,
            get(q.haystack)?,
            q.class,
            opts.threshold,
            classes,
            point,
        ))
    };
    // (control, query index, score)
    let mut out: Vec<(&str, usize, MapScore)> = Vec::new();

    // Needle shuffle: a needle of another kind, drawn by a generator seeded by the query.
    let needle_class = |i: usize| -> Result<Option<ClassId>, EvalError> {
        Ok(get(i)?.circles.first().map(|c| c.class))
    };
    let mut shuffled: Vec<(usize, usize)> = Vec::new();
    for (qi, q) in queries.iter().enumerate() {
        let others: Vec<usize> = protocol
            .needles
            .iter()
            .copied()
            .filter(|&n| needle_class(n).ok().flatten().is_some_and(|c| c != q.class))
            .collect();
        if others.is_empty() {
            continue;
        }
        let mut rng = crate::domain::Rng::derive(protocol.seed ^ 0x5_4FF1E, qi as u64);
        shuffled.push((qi, others[rng.below(others.len())]));
    }
    for chunk in shuffled.chunks(bs) {
        let hays: Vec<&EvalScene> = chunk
            .iter()
            .map(|&(qi, _)| get(queries[qi].haystack))
            .collect::<Result<_, _>>()?;
        let protos: Vec<&Prototype> = chunk
            .iter()
            .map(|(_, n)| {
                prototypes
                    .get(n)
                    .ok_or_else(|| EvalError::Data(format!("needle {n} has no prototype")))
            })
            .collect::<Result<_, _>>()?;
        for (&(qi, _), (map, point)) in chunk.iter().zip(model.answers(&hays, &protos)?) {
            out.push(("needle_shuffle", qi, score(qi, &map, point)?));
        }
    }

    // The no-learning matcher on the method's own candidates.
    let mut cands: HashMap<usize, Vec<(f32, f32)>> = HashMap::new();
    let mut wanted: Vec<usize> = protocol.haystacks.clone();
    wanted.extend(protocol.needles.iter().copied());
    wanted.sort_unstable();
    wanted.dedup();
    for chunk in wanted.chunks(bs) {
        let scenes: Vec<&EvalScene> = chunk.iter().map(|&i| get(i)).collect::<Result<_, _>>()?;
        cands.extend(chunk.iter().copied().zip(model.candidates(&scenes)?));
    }
    for (qi, q) in queries.iter().enumerate() {
        let (hay, needle) = (get(q.haystack)?, get(q.needle)?);
        let r = crate::domain::Circle::default_radius(hay.width as u32);
        let at = cands
            .get(&q.needle)
            .and_then(|c| c.first().copied())
            .unwrap_or((needle.width as f32 / 2.0, needle.height as f32 / 2.0));
        let sig = controls::signature(&needle.rgb, needle.width, needle.height, at.0, at.1, r);
        let hc = cands.get(&q.haystack).cloned().unwrap_or_default();
        let scores: Vec<f32> = hc
            .iter()
            .map(|&(x, y)| {
                let c = controls::signature(&hay.rgb, hay.width, hay.height, x, y, r);
                controls::histogram_score(&sig, &c)
            })
            .collect();
        let (map, point) = match controls::argmax(&scores) {
            Some(b) => (disc(hay, hc[b]), Some(hc[b])),
            None => (Map::zeros(hay.width, hay.height), None),
        };
        out.push(("histogram_matcher", qi, score(qi, &map, point)?));
    }

    // Oracle candidates (the true parts) and the same instance (the needle cut from the
    // haystack), where the method can run them.
    for (qi, q) in queries.iter().enumerate() {
        let hay = get(q.haystack)?;
        let proto = prototypes
            .get(&q.needle)
            .ok_or_else(|| EvalError::Data(format!("needle {} has no prototype", q.needle)))?;
        let points: Vec<(f32, f32)> = hay.circles.iter().map(|c| (c.x, c.y)).collect();
        if let Some(sc) = model.oracle_scores(hay, &points, proto)? {
            let (map, point) = match controls::argmax(&sc) {
                Some(b) => (disc(hay, points[b]), Some(points[b])),
                None => (Map::zeros(hay.width, hay.height), None),
            };
            out.push(("oracle_candidates", qi, score(qi, &map, point)?));
        }
        if let Some(c) = hay.circles.iter().find(|c| c.class == q.class) {
            if let Some(p) = model.prototype_at(hay, (c.x, c.y))? {
                if let Some((map, point)) = model.answers(&[hay], &[&p])?.pop() {
                    out.push(("same_instance", qi, score(qi, &map, point)?));
                }
            }
        }
    }

    let mut figures = Vec::new();
    for control in [
        "needle_shuffle",
        "histogram_matcher",
        "oracle_candidates",
        "same_instance",
    ] {
        for (group, kind) in [
            ("held_out", QueryKind::HeldOut),
            ("known", QueryKind::Known),
        ] {
            let rows: Vec<&MapScore> = out
                .iter()
                .filter(|(c, qi, _)| *c == control && results[*qi].kind == kind)
                .map(|(_, _, s)| s)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len();
            let k = rows.iter().filter(|s| s.correct).count();
            let hits = rows.iter().filter(|s| s.point_hit).count();
            figures.push(ControlFigure {
                control: control.into(),
                group: group.into(),
                queries: n,
                accuracy: Some(k as f64 / n as f64),
                ci95: controls::wilson(k, n),
                point_hit: Some(hits as f64 / n as f64),
            });
        }
    }
    Ok(figures)
}

/// Up to `n` examples among the kept maps: held-out queries first, about half correct and
/// half wrong where both exist, in query order.
fn pick_examples<'a>(
    kept: &'a [(usize, Map)],
    results: &[QueryResult],
    n: usize,
) -> Vec<(usize, &'a Map)> {
    let mut ordered: Vec<&(usize, Map)> = kept.iter().collect();
    ordered.sort_by_key(|(i, _)| (results[*i].kind != QueryKind::HeldOut, *i));
    let right: Vec<_> = ordered
        .iter()
        .filter(|(i, _)| results[*i].gated.correct)
        .collect();
    let wrong: Vec<_> = ordered
        .iter()
        .filter(|(i, _)| !results[*i].gated.correct)
        .collect();
    let mut out: Vec<(usize, &Map)> = Vec::new();
    let (mut a, mut b) = (right.iter(), wrong.iter());
    while out.len() < n {
        let mut progressed = false;
        for it in [&mut a, &mut b] {
            if out.len() < n {
                if let Some((i, m)) = it.next() {
                    out.push((*i, m));
                    progressed = true;
                }
            }
        }
        if !progressed {
            break;
        }
    }
    out.sort_by_key(|(i, _)| *i);
    out
}

/// A small fixed validation set for learning curves during training
/// (`needle train --eval-every N`): the scenes loaded once, the protocol fixed.
pub struct HookState {
    pub scenes: BTreeMap<usize, EvalScene>,
    pub protocol: Protocol,
    pub classes: ClassTable,
    pub opts: EvalOptions,
    pub device: candle_core::Device,
}

impl HookState {
    /// The hold-out protocol when `holdout` names two classes, else the re-training split
    /// (whose training side, [`super::split_80_20`]'s first part, is what training should
    /// use), capped at `max_queries` queries (24 to 64 keep it quick).
    pub fn new(
        data: &EvalData,
        holdout: &[ClassId],
        seed: u64,
        max_queries: usize,
        spec: &InputSpec,
        needle_crop: Option<f32>,
        device: &candle_core::Device,
    ) -> Result<Self, EvalError> {
        let infos = data.scene_classes()?;
        let opts = super::ProtocolOptions {
            max_queries: Some(max_queries.max(1)),
            ..Default::default()
        };
        let protocol = if holdout.len() >= 2 {
            super::holdout_protocol(&infos, holdout, seed, &opts, data.classes())?
        } else {
            super::split_protocol(&infos, &data.ids(), seed, &opts)?
        };
        let scenes = data.load(&protocol.scenes(), spec, needle_crop, device)?;
        Ok(Self {
            scenes,
            protocol,
            device: device.clone(),
            classes: data.classes().clone(),
            opts: EvalOptions {
                examples: 0,
                controls: false,
                ..Default::default()
            },
        })
    }

    /// One evaluation of the network as it stands at `iteration`: [`EvalReport::summary`]
    /// plus the iteration.
    pub fn run(&self, iteration: u64, model: &Model) -> Result<serde_json::Value, EvalError> {
        let out = evaluate(
            model,
            &self.scenes,
            &self.protocol,
            &self.classes,
            &self.opts,
        )?;
        let mut s = out.report.summary();
        s["iteration"] = serde_json::json!(iteration);
        Ok(s)
    }
}

#[cfg(test)]
mod tests;
