//! Model files: the weights as safetensors plus a JSON card beside them (`NAME.safetensors`
//! and `NAME.json`) that says what network they belong to, which classes it was trained
//! on, its metrics and the weights' sha256. The card is written last and atomically; a
//! model whose weights do not match its card's hash is refused, never loaded half-broken.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::data::{sha256_hex, write_atomic};
use crate::model::compare::CompareNet;
use crate::model::net::OneShotNet;
use crate::model::preset::Method;
use crate::model::preset::ModelConfig;
use crate::model::weighting::AuxNet;
use crate::model::weights;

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

/// The network and the paper's auxiliary weighting net. They live in two VarMaps: a model
/// file holds the network alone (inference needs nothing else), a training checkpoint
/// holds both (an exact resume needs the auxnet too).
pub struct Built {
    pub varmap: VarMap,
    pub net: OneShotNet,
    pub aux_varmap: VarMap,
    pub aux: AuxNet,
}

pub fn build(cfg: &ModelConfig, device: &Device) -> Result<Built, crate::model::ModelError> {
    let varmap = VarMap::new();
    let net = OneShotNet::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
    let aux_varmap = VarMap::new();
    let aux = AuxNet::new(VarBuilder::from_varmap(&aux_varmap, DType::F32, device))?;
    Ok(Built {
        varmap,
        net,
        aux_varmap,
        aux,
    })
}

impl Built {
    /// Every variable of both nets by checkpoint name (the auxnet's start with `aux.`).
    pub fn named_vars(&self) -> std::collections::BTreeMap<String, candle_core::Var> {
        let mut out = std::collections::BTreeMap::new();
        for vm in [&self.varmap, &self.aux_varmap] {
            let data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
            out.extend(data.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        out
    }

    /// Both nets' weights in one safetensors buffer.
    pub fn checkpoint_bytes(&self) -> Result<Vec<u8>, crate::model::ModelError> {
        let vars = self.named_vars();
        safetensors::serialize(
            vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())),
            None,
        )
        .map_err(|e| crate::model::ModelError::Invalid(format!("cannot encode weights: {e}")))
    }

    /// Restores both nets from [`Built::checkpoint_bytes`], through the strict loader of
    /// each (every variable present, same shapes, finite).
    pub fn load_checkpoint_bytes(&self, bytes: &[u8]) -> Result<(), crate::model::ModelError> {
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
            crate::model::ModelError::Invalid(format!("not a safetensors file: {e}"))
        })?;
        let (mut aux, mut net) = (Vec::new(), Vec::new());
        for (name, view) in st.tensors() {
            if name.starts_with("aux.") {
                aux.push((name, view));
            } else {
                net.push((name, view));
            }
        }
        let enc = |v: Vec<(String, safetensors::tensor::TensorView<'_>)>| {
            safetensors::serialize(v, None).map_err(|e| {
                crate::model::ModelError::Invalid(format!("cannot re-encode weights: {e}"))
            })
        };
        let (net, aux) = (enc(net)?, enc(aux)?);
        weights::load_safetensors(&self.varmap, &net)?;
        weights::load_safetensors(&self.aux_varmap, &aux)
    }
}

/// A model file's network, loaded and checked. `infer::Model` is what inference uses; this
/// is the file layer's part of it.
/// A loaded network of either method (the card's preset says which).
#[derive(Debug, Clone)]
pub enum Network {
    Paper(OneShotNet),
    Compare(CompareNet),
}

pub struct LoadedModel {
    pub net: Network,
    pub varmap: VarMap,
    pub card: ModelCard,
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

/// Loads and checks a model: the card, the hash, every tensor's presence, shape and
/// finiteness.
pub fn load(path: &Path, device: &Device) -> Result<LoadedModel, ModelFileError> {
    let card = read_card(path)?;
    let bytes = std::fs::read(path).map_err(|e| {
        ModelFileError::Io(format!("cannot read the model {}: {e}", path.display()))
    })?;
    from_bytes(card, &bytes, device, &path.display().to_string())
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

/// [`load`] from bytes already in memory (the bundled model): the same checks.
pub fn from_bytes(
    card: ModelCard,
    weights: &[u8],
    device: &Device,
    name: &str,
) -> Result<LoadedModel, ModelFileError> {
    verify(&card, weights, name)?;
    let bad = |e: crate::model::ModelError| ModelFileError::Invalid(format!("{name}: {e}"));
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let net = match card.config.preset.method() {
        Method::Paper => Network::Paper(OneShotNet::new(&card.config, vb).map_err(bad)?),
        Method::Compare => Network::Compare(CompareNet::new(&card.config, vb).map_err(bad)?),
    };
    weights::load_safetensors(&varmap, weights).map_err(bad)?;
    Ok(LoadedModel { net, varmap, card })
}
