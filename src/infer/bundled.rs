//! The bundled model: `datasets/bundled/model.safetensors` and its card `model.json`, built
//! into the binary, so that `needle segment`, `needle eval` and the app have a model wherever
//! the binary runs, before anything is trained. Its weights are checked against the card's
//! sha256 every time it is loaded (a mismatch is an error, never a half-broken model); the
//! card is the only place that states the hash, so replacing the two files replaces it.
//!
//! `NEEDLE_BUNDLED=off` in the environment hides it (tests of "no model anywhere").

use std::path::PathBuf;

use candle_core::Device;

use super::{InferError, Model, Source};
use crate::modelfile::{self, ModelCard};

/// The weights built into the binary.
pub const WEIGHTS: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/datasets/bundled/model.safetensors"
));

/// The card built into the binary (JSON).
pub const CARD: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/datasets/bundled/model.json"
));

/// What the built-in copy is called in messages.
const NAME: &str = "built into this binary (datasets/bundled/model.safetensors)";

/// The environment variable that switches the built-in model off (`off`).
pub const ENV: &str = "NEEDLE_BUNDLED";

/// Whether `NEEDLE_BUNDLED=off` hides the built-in model.
pub fn switched_off() -> bool {
    std::env::var(ENV).is_ok_and(|v| v.eq_ignore_ascii_case("off"))
}

/// The model to serve when the workspace has none.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BundledModel {
    /// The one built into the binary, unless `NEEDLE_BUNDLED=off`.
    Embedded,
    /// A model file standing in for it (benchmarks, tests); skipped when it is not there.
    File(PathBuf),
    /// None.
    Off,
}

impl BundledModel {
    /// Loads it: `Ok(None)` when there is none (off, switched off, or a stand-in file that
    /// does not exist), an error when it is there but does not load.
    pub fn load(&self, device: &Device) -> Result<Option<Model>, InferError> {
        match self {
            BundledModel::Off => Ok(None),
            BundledModel::Embedded if switched_off() => Ok(None),
            BundledModel::Embedded => {
                let card = modelfile::parse_card(CARD, NAME)?;
                let loaded = modelfile::from_bytes(card, WEIGHTS, NAME)?;
                Ok(Some(Model::from_loaded(
                    loaded,
                    Source::Bundled(None),
                    device,
                )?))
            }
            BundledModel::File(p) if !p.exists() => Ok(None),
            BundledModel::File(p) => {
                let loaded = modelfile::load(p)?;
                Ok(Some(Model::from_loaded(
                    loaded,
                    Source::Bundled(Some(p.clone())),
                    device,
                )?))
            }
        }
    }

    /// For messages and the audit log: the stand-in's path, or where the built-in one
    /// came from.
    pub fn describe(&self) -> String {
        match self {
            BundledModel::File(p) => p.display().to_string(),
            _ => NAME.to_string(),
        }
    }
}

/// The check the built-in model goes through when it loads, on any bytes: the card parses
/// and the weights' sha256 is the card's. Returns the card.
pub fn check(weights: &[u8], card: &[u8]) -> Result<ModelCard, InferError> {
    let card = modelfile::parse_card(card, NAME)?;
    modelfile::verify(&card, weights, NAME)?;
    Ok(card)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_model_matches_its_card_and_loads() {
        let card = check(WEIGHTS, CARD).unwrap();
        assert_eq!(crate::data::sha256_hex(WEIGHTS), card.sha256);
        let m = BundledModel::Embedded.load(&Device::Cpu);
        if switched_off() {
            assert!(m.unwrap().is_none());
            return;
        }
        let m = m.unwrap().expect("the built-in model");
        assert_eq!(m.sha256(), card.sha256);
        assert_eq!(m.source(), &Source::Bundled(None));
        assert!(m.label().starts_with("bundled"), "{}", m.label());
    }

    #[test]
    fn altered_bytes_are_refused() {
        let mut w = WEIGHTS.to_vec();
        let mid = w.len() / 2;
        w[mid] ^= 1;
        let e = check(&w, CARD).unwrap_err();
        assert!(e.to_string().contains("corrupt"), "{e}");
        assert!(e.to_string().contains("built into this binary"), "{e}");
        // A card that is not one.
        assert!(check(WEIGHTS, b"{}").is_err());
        let mut c: serde_json::Value = serde_json::from_slice(CARD).unwrap();
        c["sha256"] = serde_json::json!("00".repeat(32));
        let e = check(WEIGHTS, &serde_json::to_vec(&c).unwrap()).unwrap_err();
        assert!(e.to_string().contains("corrupt"), "{e}");
    }

    #[test]
    fn off_and_a_missing_stand_in_are_no_model() {
        assert!(BundledModel::Off.load(&Device::Cpu).unwrap().is_none());
        let f = BundledModel::File(PathBuf::from("/no/such/model.safetensors"));
        assert!(f.load(&Device::Cpu).unwrap().is_none());
    }
}
