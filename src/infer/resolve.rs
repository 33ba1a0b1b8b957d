//! Which model a command uses, in one order for every command that needs one: `--model`
//! (a store id, or a model file), then the home's active model, then the bundled model
//! ([`super::BundledModel`]), else "no model". The live engine starts the same way (its
//! active model, with a fallback to older ones, then the bundled one: `engine::registry`)
//! from the same loaders, [`Model::load_stored`] and [`super::BundledModel::load`].

use std::path::{Path, PathBuf};

use candle_core::Device;

use super::{BundledModel, InferError, Model, Result};
use crate::workspace::Workspace;

/// The model `wanted` names, else the active model of the home, else `bundled`.
///
/// The store is opened only when the home already has one: a command that only reads
/// (`needle segment` on a fresh machine) must not create a workspace. Loading a model is
/// blocking work (decoding and checking a file): call this from a command's thread.
pub async fn resolve(
    home: &Path,
    wanted: Option<&str>,
    bundled: &BundledModel,
    device: &Device,
) -> Result<Model> {
    resolve_in(home, None, wanted, bundled, device).await
}

/// [`resolve`] for a home whose store may be a plant's shared one (`shared`: its URL),
/// which always exists; its model files come from the store when the home lacks them.
pub async fn resolve_in(
    home: &Path,
    shared: Option<&str>,
    wanted: Option<&str>,
    bundled: &BundledModel,
    device: &Device,
) -> Result<Model> {
    let has_store = shared.is_some() || Workspace::has_store(home);
    let open = || Workspace::open_at(home, shared, Default::default());
    if let Some(m) = wanted {
        let path = PathBuf::from(m);
        if path.exists() {
            return Model::load_file(&path, device);
        }
        let Ok(id) = m.parse::<i64>() else {
            return Err(InferError::NoSuchFile(path));
        };
        if !has_store {
            return Err(InferError::NoStore {
                id,
                home: home.to_path_buf(),
            });
        }
        let ws = open()?;
        let store = ws.store().await?;
        let row = store.model(id).await.map_err(InferError::UnknownModel);
        let fetched = match &row {
            Ok(r) => fetch_stored(&ws, &store, r).await,
            Err(_) => Ok(()),
        };
        store.close().await;
        fetched?;
        return Model::load_stored(&ws, &row?, device);
    }
    if has_store {
        let ws = open()?;
        let store = ws.store().await?;
        let row = store.active_model().await;
        let fetched = match &row {
            Ok(Some(r)) => fetch_stored(&ws, &store, r).await,
            _ => Ok(()),
        };
        store.close().await;
        fetched?;
        if let Some(row) = row? {
            return Model::load_stored(&ws, &row, device);
        }
    }
    bundled.load(device)?.ok_or(InferError::NoModel)
}

/// Makes a stored model's files (weights and card) present under the home: fetched from a
/// shared store when this home lacks them (checked there by sha256, and again by
/// [`Model::load_stored`] against the row). A home's own store has them already.
pub async fn fetch_stored(
    ws: &Workspace,
    store: &crate::store::Store,
    row: &crate::store::ModelRow,
) -> Result<()> {
    let card = crate::modelfile::card_path(Path::new(&row.file));
    ws.fetch(store, &row.file).await?;
    ws.fetch(store, &card.to_string_lossy()).await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::Source;
    use crate::model::preset::{Channels, ModelConfig, Preset};
    use crate::modelfile::{self, ModelCard};
    use crate::store::Origin;

    fn write_tiny(dir: &Path, seed: u64) -> PathBuf {
        let cfg = ModelConfig {
            preset: Preset::tiny(),
            channels: Channels::Rgb,
        };
        let bytes = crate::infer::method::random_weights(&cfg, seed, &Device::Cpu).unwrap();
        let card = ModelCard {
            format: modelfile::CARD_FORMAT.into(),
            version: 1,
            config: cfg,
            classes: vec!["Axis".into()],
            iterations: 0,
            training: serde_json::Value::Null,
            metrics: serde_json::Value::Null,
            sha256: String::new(),
            created_ms: 0,
        };
        modelfile::write(dir, &bytes, card).unwrap()
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    #[test]
    fn the_order_is_model_then_active_then_bundled_then_none() {
        let tmp = tempfile::tempdir().unwrap();
        let home = tmp.path().join("home");
        let dev = Device::Cpu;
        let stand_in = write_tiny(&tmp.path().join("bundled"), 1);
        let bundled = BundledModel::File(stand_in.clone());
        let r = rt();

        // A fresh home: the bundled model, and no workspace is made.
        let m = r.block_on(resolve(&home, None, &bundled, &dev)).unwrap();
        assert_eq!(m.source(), &Source::Bundled(Some(stand_in.clone())));
        assert!(!home.exists());
        // No bundled model either: "no model", still no workspace.
        let e = r
            .block_on(resolve(&home, None, &BundledModel::Off, &dev))
            .err()
            .unwrap();
        assert!(matches!(e, InferError::NoModel) && e.is_bad_input(), "{e}");
        assert!(!home.exists());
        // An id without a store, a path that is not there.
        let e = r
            .block_on(resolve(&home, Some("3"), &bundled, &dev))
            .err()
            .unwrap();
        assert!(matches!(e, InferError::NoStore { id: 3, .. }), "{e}");
        let e = r
            .block_on(resolve(&home, Some("/no/such.safetensors"), &bundled, &dev))
            .err()
            .unwrap();
        assert!(e.to_string().contains("does not exist"), "{e}");

        // A home with an active model: it wins over the bundled one.
        let ws = Workspace::open(&home).unwrap();
        let file = write_tiny(&ws.models_dir(), 2);
        let row = r.block_on(async {
            let store = ws.store().await.unwrap();
            let card = modelfile::read_card(&file).unwrap();
            let row = store
                .register_model(crate::store::NewModel {
                    file: file
                        .strip_prefix(&ws.root)
                        .unwrap()
                        .to_string_lossy()
                        .into_owned(),
                    sha256: card.sha256.clone(),
                    preset_json: serde_json::to_string(&card.config).unwrap(),
                    classes_json: "[]".into(),
                    metrics_json: "{}".into(),
                    training_run_id: None,
                    run_epoch: None,
                })
                .await
                .unwrap();
            store.promote(row.id, Origin::Cli, None).await.unwrap();
            store.close().await;
            row
        });
        let m = r.block_on(resolve(&home, None, &bundled, &dev)).unwrap();
        assert!(matches!(m.source(), Source::Stored { id, .. } if *id == row.id));
        assert!(m.label().starts_with(&format!("model {}", row.id)));
        // --model beats both: by id, and by path.
        let m = r
            .block_on(resolve(&home, Some(&row.id.to_string()), &bundled, &dev))
            .unwrap();
        assert!(matches!(m.source(), Source::Stored { .. }));
        let m = r
            .block_on(resolve(
                &home,
                Some(stand_in.to_str().unwrap()),
                &BundledModel::Off,
                &dev,
            ))
            .unwrap();
        assert_eq!(m.source(), &Source::File(stand_in));
        // An id the store does not have.
        let e = r
            .block_on(resolve(&home, Some("99"), &bundled, &dev))
            .err()
            .unwrap();
        assert!(
            matches!(e, InferError::UnknownModel(_)) && e.is_bad_input(),
            "{e}"
        );
    }
}
