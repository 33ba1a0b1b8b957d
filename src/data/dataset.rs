//! needle's dataset format on disk (documented in `datasets/README.md`): one `dataset.json`
//! naming the classes and, per scene, the RGB image, the optional depth image and instance
//! mask, and every part's class and pickup point. Paths inside are relative to the folder
//! and are checked never to leave it.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::calibration::CalibrationFile;
use super::DataError;
use crate::domain::{Circle, ClassTable};

pub const DATASET_FILE: &str = "dataset.json";
pub const FORMAT_NAME: &str = "needle";
pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// Always "needle".
    pub format: String,
    pub version: u32,
    /// Class names; an object's `class` must be one of them.
    pub classes: Vec<String>,
    /// Free text: how the data was made (for example `needle synth --seed 1`).
    #[serde(default)]
    pub source: String,
    pub scenes: Vec<SceneMeta>,
    /// One-shot episodes over the scenes (`needle synth --episodes`); absent in older
    /// files and in plain datasets.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub episodes: Vec<EpisodeMeta>,
}

/// One episode: a needle scene, a haystack scene, and which kind is wanted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub id: String,
    /// The wanted class: the needle's kind.
    pub target: String,
    /// Scene ids.
    pub haystack: String,
    pub needle: String,
    /// A needle scene per other class of the haystack, for the switch test.
    #[serde(default)]
    pub switch_needles: BTreeMap<String, String>,
    /// The haystack holds no instance of the target.
    #[serde(default)]
    pub absent: bool,
    /// Every instance has a random colour, so only shape tells kinds apart.
    #[serde(default)]
    pub random_colour: bool,
    /// What each haystack object is to the target, in object order: `target`,
    /// `same_shape` (the target's shape in another colour, class `KIND.vK`),
    /// `same_colour` (another kind in the target's colour) or `distractor`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub roles: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneMeta {
    pub id: String,
    /// RGB PNG or JPEG, relative to the dataset folder.
    pub rgb: String,
    /// 16-bit grey PNG in millimetres, 0 = no reading.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    /// 8-bit grey PNG: 0 = background, k = the visible pixels of `objects[k - 1]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<String>,
    pub width: u32,
    pub height: u32,
    pub objects: Vec<ObjectMeta>,
    /// The camera that took the scene, in the calibration file's layout
    /// (`data::calibration`): `needle synth` writes each scene's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationFile>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectMeta {
    pub class: String,
    /// Pickup point in the scene's own pixels.
    pub x: f32,
    pub y: f32,
    /// Circle radius in the scene's own pixels (15 px at 256x192).
    pub radius: f32,
    /// Distance from the camera at the pickup point, for errors in cm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_mm: Option<f32>,
    /// The pickup point in the scene calibration's robot frame, mm: what the pickup pixel
    /// shows at `depth_mm` (the truth for a point measured with depth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_mm: Option<[f32; 3]>,
    /// Where the renderer put the pickup point on the table, robot frame x, y in mm (the
    /// truth for a point found on the table plane, without depth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub table_mm: Option<[f32; 2]>,
}

impl SceneMeta {
    /// A needle image shows exactly one part.
    pub fn is_needle(&self) -> bool {
        self.objects.len() == 1
    }

    /// The objects as circles with ids from `classes`; unknown names are an error.
    pub fn circles(&self, classes: &ClassTable) -> Result<Vec<Circle>, DataError> {
        self.objects
            .iter()
            .map(|o| {
                let class = classes.id(&o.class).ok_or_else(|| {
                    DataError::Invalid(format!(
                        "scene {} names an unknown class {:?}",
                        self.id, o.class
                    ))
                })?;
                Ok(Circle {
                    class,
                    x: o.x,
                    y: o.y,
                    radius: o.radius,
                })
            })
            .collect()
    }
}

/// An opened dataset: its folder and its validated index.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub meta: DatasetMeta,
    pub classes: ClassTable,
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Self, DataError> {
        let index = root.join(DATASET_FILE);
        let text = std::fs::read_to_string(&index)
            .map_err(|e| DataError::Io(format!("cannot read {}: {e}", index.display())))?;
        let meta: DatasetMeta = serde_json::from_str(&text).map_err(|e| {
            DataError::Invalid(format!(
                "{} is not a needle dataset index: {e}",
                index.display()
            ))
        })?;
        Self::from_meta(root, meta)
    }

    pub fn from_meta(root: &Path, meta: DatasetMeta) -> Result<Self, DataError> {
        if meta.format != FORMAT_NAME {
            return Err(DataError::Invalid(format!(
                "dataset format is {:?}, expected {FORMAT_NAME:?}",
                meta.format
            )));
        }
        if meta.version != FORMAT_VERSION {
            return Err(DataError::Invalid(format!(
                "dataset version {} is not supported (this needle reads {FORMAT_VERSION})",
                meta.version
            )));
        }
        let classes = ClassTable::new(meta.classes.clone());
        for s in &meta.scenes {
            for p in [Some(&s.rgb), s.depth.as_ref(), s.mask.as_ref()]
                .into_iter()
                .flatten()
            {
                check_relative(p)?;
            }
            s.circles(&classes)?;
            if s.width == 0 || s.height == 0 {
                return Err(DataError::Invalid(format!(
                    "scene {} has a zero size",
                    s.id
                )));
            }
        }
        check_episodes(&meta, &classes)?;
        Ok(Self {
            root: root.to_path_buf(),
            meta,
            classes,
        })
    }

    /// The absolute path of a file named in the index (already checked to stay inside).
    pub fn path(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }

    /// Writes `dataset.json` through a temp file and a rename, so a crash never leaves a
    /// half-written index.
    pub fn write_meta(root: &Path, meta: &DatasetMeta) -> Result<(), DataError> {
        std::fs::create_dir_all(root)
            .map_err(|e| DataError::Io(format!("cannot create {}: {e}", root.display())))?;
        let text = serde_json::to_string_pretty(meta)
            .map_err(|e| DataError::Invalid(format!("cannot encode the index: {e}")))?;
        crate::data::write_atomic(&root.join(DATASET_FILE), text.as_bytes())
    }
}

/// Every episode names scenes the dataset holds and classes it lists.
fn check_episodes(meta: &DatasetMeta, classes: &ClassTable) -> Result<(), DataError> {
    if meta.episodes.is_empty() {
        return Ok(());
    }
    let scenes: std::collections::HashMap<&str, &SceneMeta> =
        meta.scenes.iter().map(|s| (s.id.as_str(), s)).collect();
    let scene = |e: &EpisodeMeta, what: &str, id: &str| {
        scenes.get(id).copied().ok_or_else(|| {
            DataError::Invalid(format!(
                "episode {} names a {what} scene {id:?} that the dataset does not hold",
                e.id
            ))
        })
    };
    for e in &meta.episodes {
        for class in std::iter::once(&e.target).chain(e.switch_needles.keys()) {
            if classes.id(class).is_none() {
                return Err(DataError::Invalid(format!(
                    "episode {} names an unknown class {class:?}",
                    e.id
                )));
            }
        }
        let hay = scene(e, "haystack", &e.haystack)?;
        scene(e, "needle", &e.needle)?;
        for id in e.switch_needles.values() {
            scene(e, "switch needle", id)?;
        }
        if !e.roles.is_empty() && e.roles.len() != hay.objects.len() {
            return Err(DataError::Invalid(format!(
                "episode {} lists {} roles for {} haystack objects",
                e.id,
                e.roles.len(),
                hay.objects.len()
            )));
        }
    }
    Ok(())
}

/// A path from an index file must be relative and must not climb out of its folder.
pub fn check_relative(p: &str) -> Result<(), DataError> {
    let path = Path::new(p);
    let ok = !p.is_empty()
        && !p.contains('\0')
        && !p.contains('\\')
        && path
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if ok {
        Ok(())
    } else {
        Err(DataError::Invalid(format!(
            "path {p:?} in the index must be relative and stay inside the dataset folder"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_leave_the_folder_are_refused() {
        for bad in [
            "../x.png",
            "/etc/passwd",
            "a/../../b",
            "",
            "a\\..\\b",
            "c:\\x",
        ] {
            assert!(check_relative(bad).is_err(), "{bad}");
        }
        for good in ["rgb/000001.png", "./x.png", "a/b/c.jpg"] {
            assert!(check_relative(good).is_ok(), "{good}");
        }
    }

    #[test]
    fn unknown_class_and_wrong_format_are_errors() {
        let scene = SceneMeta {
            id: "1".into(),
            rgb: "rgb/1.png".into(),
            depth: None,
            mask: None,
            width: 64,
            height: 48,
            calibration: None,
            objects: vec![ObjectMeta {
                class: "Gear".into(),
                x: 1.0,
                y: 1.0,
                radius: 3.0,
                depth_mm: None,
                robot_mm: None,
                table_mm: None,
            }],
        };
        let meta = DatasetMeta {
            format: "needle".into(),
            version: 1,
            classes: vec!["Axis".into()],
            source: String::new(),
            scenes: vec![scene],
            episodes: Vec::new(),
        };
        let e = Dataset::from_meta(Path::new("/tmp"), meta.clone()).unwrap_err();
        assert!(e.to_string().contains("unknown class"), "{e}");
        let mut m2 = meta.clone();
        m2.format = "coco".into();
        assert!(Dataset::from_meta(Path::new("/tmp"), m2).is_err());
    }

    #[test]
    fn episodes_must_name_existing_scenes_and_old_files_still_read() {
        let scene = |id: &str| SceneMeta {
            id: id.into(),
            rgb: format!("rgb/{id}.png"),
            depth: None,
            mask: None,
            width: 64,
            height: 48,
            calibration: None,
            objects: vec![ObjectMeta {
                class: "Axis".into(),
                x: 1.0,
                y: 1.0,
                radius: 3.0,
                depth_mm: None,
                robot_mm: None,
                table_mm: None,
            }],
        };
        let mut meta = DatasetMeta {
            format: "needle".into(),
            version: 1,
            classes: vec!["Axis".into()],
            source: String::new(),
            scenes: vec![scene("h"), scene("n")],
            episodes: vec![EpisodeMeta {
                id: "0".into(),
                target: "Axis".into(),
                haystack: "h".into(),
                needle: "n".into(),
                switch_needles: BTreeMap::new(),
                absent: false,
                random_colour: false,
                roles: vec!["target".into()],
            }],
        };
        assert!(Dataset::from_meta(Path::new("/tmp"), meta.clone()).is_ok());
        let text = serde_json::to_string(&meta).unwrap();
        assert!(text.contains("\"episodes\""));
        meta.episodes[0].needle = "x".into();
        let e = Dataset::from_meta(Path::new("/tmp"), meta.clone()).unwrap_err();
        assert!(e.to_string().contains("needle scene \"x\""), "{e}");
        meta.episodes.clear();
        let text = serde_json::to_string(&meta).unwrap();
        assert!(
            !text.contains("episodes"),
            "no field when there are none: {text}"
        );
        let old: DatasetMeta = serde_json::from_str(
            r#"{"format":"needle","version":1,"classes":["Axis"],"scenes":[]}"#,
        )
        .unwrap();
        assert!(old.episodes.is_empty());
    }
}
