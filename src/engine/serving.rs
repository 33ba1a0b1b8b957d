//! What serves a home: its store's active model, else the bundled one, in words and
//! figures (`needle status` and the terminal app's models screen say the same).

use crate::store::ModelRow;

/// What serves: the store's active model, else the bundled one built into the binary
/// (unless `NEEDLE_BUNDLED=off`), with its method, training and validation figures.
pub fn describe(active: Option<&ModelRow>) -> serde_json::Value {
    let figures = |m: &serde_json::Value| {
        let v = m.get("validation").unwrap_or(m);
        match (v["accuracy"].as_f64(), v["queries"].as_u64()) {
            (Some(a), Some(q)) => format!(", validation accuracy {a:.3} on {q} queries"),
            (Some(a), None) => format!(", validation accuracy {a:.3}"),
            _ => String::new(),
        }
    };
    if let Some(m) = active {
        let preset = m.preset["preset"]["name"]
            .as_str()
            .or(m.preset["name"].as_str())
            .unwrap_or("?");
        let method = crate::model::preset::Preset::by_name(preset)
            .map(|p| p.method().to_string())
            .unwrap_or_else(|| "?".into());
        let iterations = m.metrics["iterations"].as_u64();
        return serde_json::json!({
            "model_id": m.id, "bundled": false, "method": method, "preset": preset,
            "file": m.file, "metrics": m.metrics,
            "summary": format!(
                "model {} ({method}, preset {preset}{}{})",
                m.id,
                iterations.map_or(String::new(), |i| format!(", {i} iterations")),
                figures(&m.metrics)
            ),
        });
    }
    if crate::infer::bundled::switched_off() {
        return serde_json::json!({ "bundled": false, "summary": "none (NEEDLE_BUNDLED=off)" });
    }
    match crate::modelfile::parse_card(crate::infer::bundled::CARD, "bundled") {
        Ok(card) => {
            let method = card.config.preset.method().to_string();
            serde_json::json!({
                "model_id": null, "bundled": true, "method": method,
                "preset": card.config.preset.name, "iterations": card.iterations,
                "classes": card.classes.len(), "training": card.training, "metrics": card.metrics,
                "summary": format!(
                    "the bundled model ({method}, preset {}, {} iterations{}; built into needle, see datasets/bundled/README.md)",
                    card.config.preset.name, card.iterations, figures(&card.metrics)
                ),
            })
        }
        Err(e) => {
            serde_json::json!({ "bundled": true, "summary": format!("the bundled model, whose card does not read: {e}") })
        }
    }
}
