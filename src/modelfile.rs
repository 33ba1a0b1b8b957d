//! Model files: the weights as safetensors plus a JSON card beside them (`NAME.safetensors`
//! and `NAME.json`) that says what network they belong to, which classes it was trained
//! on, its metrics and the weights' sha256. The card is written last and atomically; a
//! model whose weights do not match its card's hash is refused, never loaded half-broken.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{sha256_hex, write_atomic};
use crate::model::preset::ModelConfig;

pub const CARD_FORMAT: &str = "needle-model";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    pub format: String,
    pub version: u32,
    pub config: ModelConfig,
    pub classes: Vec<String>,
    pub iterations: u64,
    /// The training settings, as given (free-form JSON so that old cards still read).
    #[serde(default)]
    pub training: serde_json::Value,
    #[serde(default)]
    pub metrics: serde_json::Value,
    pub sha256: String,
    pub created_ms: i64,
}

impl ModelCard {
    /// The needle crop the model was trained with (`TrainConfig::needle_crop`): needles
    /// shown to it are cropped the same way.
    pub fn needle_crop(&self) -> Option<f32> {
        self.training
            .get("needle_crop")
            .and_then(|v| v.as_f64())
            .map(|f| f as f32)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("{0}")]
    Io(String),
    #[error("{0}")]
    Invalid(String),
}

impl From<crate::data::DataError> for ModelFileError {
    fn from(e: crate::data::DataError) -> Self {
        ModelFileError::Io(e.to_string())
    }
}

/// A model file's card and weights, the hash checked. The network is built and the weights
/// checked against it (every tensor present, its shape, finite) by `infer`, which knows
/// the methods; this is the file layer's part.
pub struct LoadedModel {
    pub card: ModelCard,
    /// The weights as safetensors, exactly the file's bytes.
    pub weights: Vec<u8>,
}

pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// The card's path for a weights file.
pub fn card_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// Writes `dir/model-<sha16>.safetensors` and its card; returns the weights path.
pub fn write(
    dir: &Path,
    weights_bytes: &[u8],
    mut card: ModelCard,
) -> Result<PathBuf, ModelFileError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| ModelFileError::Io(format!("cannot create {}: {e}", dir.display())))?;
    card.sha256 = sha256_hex(weights_bytes);
    let path = dir.join(format!("model-{}.safetensors", &card.sha256[..16]));
    write_atomic(&path, weights_bytes)?;
    let json = serde_json::to_vec_pretty(&card)
        .map_err(|e| ModelFileError::Invalid(format!("cannot encode the model card: {e}")))?;
    write_atomic(&card_path(&path), &json)?;
    Ok(path)
}

pub fn read_card(path: &Path) -> Result<ModelCard, ModelFileError> {
    let cp = card_path(path);
    let text = std::fs::read(&cp).map_err(|e| {
        ModelFileError::Io(format!("cannot read the model card {}: {e}", cp.display()))
    })?;
    parse_card(&text, &cp.display().to_string())
}

/// A card from its JSON; `name` says which in messages.
pub fn parse_card(text: &[u8], name: &str) -> Result<ModelCard, ModelFileError> {
    let card: ModelCard = serde_json::from_slice(text)
        .map_err(|e| ModelFileError::Invalid(format!("{name} is not a needle model card: {e}")))?;
    if card.format != CARD_FORMAT {
        return Err(ModelFileError::Invalid(format!(
            "{name} is not a needle model card"
        )));
    }
    Ok(card)
}

/// Reads a model file and its card, and checks the weights' hash against the card's.
pub fn load(path: &Path) -> Result<LoadedModel, ModelFileError> {
    let card = read_card(path)?;
    let bytes = std::fs::read(path).map_err(|e| {
        ModelFileError::Io(format!("cannot read the model {}: {e}", path.display()))
    })?;
    verify(&card, &bytes, &path.display().to_string())?;
    Ok(LoadedModel {
        card,
        weights: bytes,
    })
}

/// The weights' sha256 is the card's; `name` says which model in the message.
pub fn verify(card: &ModelCard, weights: &[u8], name: &str) -> Result<(), ModelFileError> {
    if sha256_hex(weights) != card.sha256 {
        return Err(ModelFileError::Invalid(format!(
            "the model {name} is corrupt (its sha256 does not match its card)"
        )));
    }
    Ok(())
}

/// [`load`] from bytes already in memory (the bundled model): the same check.
pub fn from_bytes(
    card: ModelCard,
    weights: &[u8],
    name: &str,
) -> Result<LoadedModel, ModelFileError> {
    verify(&card, weights, name)?;
    Ok(LoadedModel {
        card,
        weights: weights.to_vec(),
    })
}
