//! COCO export. Every circle is written both as a polygon (what COCO tools draw) and as a
//! keypoint (the pickup point), plus its exact centre and radius, so that a round trip
//! through COCO loses nothing (peers lose circles on export).

use serde_json::{json, Value};

use super::DataError;

/// Sides of the polygon that stands for a circle.
pub const POLYGON_SIDES: usize = 32;

/// One image and its circles, in the image's own pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportImage {
    pub id: i64,
    pub file_name: String,
    pub width: u32,
    pub height: u32,
    pub circles: Vec<ExportCircle>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExportCircle {
    /// Index into the class names given to [`coco`].
    pub class: usize,
    pub x: f32,
    pub y: f32,
    pub radius: f32,
}

/// The COCO document. Category ids are class index + 1 (COCO reserves 0).
pub fn coco(images: &[ExportImage], classes: &[String]) -> Value {
    let categories: Vec<Value> = classes
        .iter()
        .enumerate()
        .map(|(i, n)| {
            json!({"id": i + 1, "name": n, "supercategory": "part",
                   "keypoints": ["pickup"], "skeleton": []})
        })
        .collect();
    let mut annotations = Vec::new();
    let mut next_id = 1u64;
    for img in images {
        for c in &img.circles {
            let poly: Vec<f64> = (0..POLYGON_SIDES)
                .flat_map(|k| {
                    let a = std::f64::consts::TAU * k as f64 / POLYGON_SIDES as f64;
                    [
                        round2(c.x as f64 + c.radius as f64 * a.cos()),
                        round2(c.y as f64 + c.radius as f64 * a.sin()),
                    ]
                })
                .collect();
            let r = c.radius as f64;
            annotations.push(json!({
                "id": next_id,
                "image_id": img.id,
                "category_id": c.class + 1,
                "segmentation": [poly],
                "area": std::f64::consts::PI * r * r,
                "bbox": [c.x as f64 - r, c.y as f64 - r, 2.0 * r, 2.0 * r],
                "iscrowd": 0,
                "keypoints": [c.x, c.y, 2],
                "num_keypoints": 1,
                "circle": {"x": c.x, "y": c.y, "radius": c.radius},
            }));
            next_id += 1;
        }
    }
    json!({
        "info": {"description": "needle labels: circles around pickup points", "version": "1.0"},
        "licenses": [],
        "images": images.iter().map(|i| json!({
            "id": i.id, "file_name": i.file_name, "width": i.width, "height": i.height
        })).collect::<Vec<_>>(),
        "categories": categories,
        "annotations": annotations,
    })
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Reads circles back from a COCO document: the exact `circle` when present, else the
/// keypoint as centre and the radius from the area (what other tools leave intact).
pub fn read_coco(doc: &Value) -> Result<(Vec<String>, Vec<ExportImage>), DataError> {
    let bad = |m: &str| DataError::Invalid(format!("not a COCO label file: {m}"));
    let cats = doc["categories"]
        .as_array()
        .ok_or_else(|| bad("no categories"))?;
    let mut ids = Vec::new();
    let mut names = Vec::new();
    for c in cats {
        ids.push(c["id"].as_i64().ok_or_else(|| bad("category without id"))?);
        names.push(
            c["name"]
                .as_str()
                .ok_or_else(|| bad("category without name"))?
                .to_string(),
        );
    }
    let mut images: Vec<ExportImage> = doc["images"]
        .as_array()
        .ok_or_else(|| bad("no images"))?
        .iter()
        .map(|i| {
            Ok(ExportImage {
                id: i["id"].as_i64().ok_or_else(|| bad("image without id"))?,
                file_name: i["file_name"].as_str().unwrap_or_default().to_string(),
                width: i["width"].as_u64().unwrap_or(0) as u32,
                height: i["height"].as_u64().unwrap_or(0) as u32,
                circles: Vec::new(),
            })
        })
        .collect::<Result<_, DataError>>()?;
    for a in doc["annotations"]
        .as_array()
        .ok_or_else(|| bad("no annotations"))?
    {
        let cat = a["category_id"]
            .as_i64()
            .ok_or_else(|| bad("annotation without category"))?;
        let class = ids
            .iter()
            .position(|&i| i == cat)
            .ok_or_else(|| bad("unknown category"))?;
        let (x, y, radius) = if a["circle"].is_object() {
            (
                a["circle"]["x"].as_f64().unwrap_or(0.0),
                a["circle"]["y"].as_f64().unwrap_or(0.0),
                a["circle"]["radius"].as_f64().unwrap_or(0.0),
            )
        } else {
            let kp = a["keypoints"]
                .as_array()
                .ok_or_else(|| bad("annotation without keypoint"))?;
            let area = a["area"].as_f64().unwrap_or(0.0);
            (
                kp.first().and_then(Value::as_f64).unwrap_or(0.0),
                kp.get(1).and_then(Value::as_f64).unwrap_or(0.0),
                (area / std::f64::consts::PI).sqrt(),
            )
        };
        let image_id = a["image_id"]
            .as_i64()
            .ok_or_else(|| bad("annotation without image"))?;
        let img = images
            .iter_mut()
            .find(|i| i.id == image_id)
            .ok_or_else(|| bad("annotation of an unknown image"))?;
        img.circles.push(ExportCircle {
            class,
            x: x as f32,
            y: y as f32,
            radius: radius as f32,
        });
    }
    Ok((names, images))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (Vec<String>, Vec<ExportImage>) {
        let classes = vec!["Axis".to_string(), "M20".to_string()];
        let images = vec![ExportImage {
            id: 7,
            file_name: "images/ab/abc.png".into(),
            width: 640,
            height: 480,
            circles: vec![
                ExportCircle {
                    class: 1,
                    x: 100.25,
                    y: 50.5,
                    radius: 37.5,
                },
                ExportCircle {
                    class: 0,
                    x: 300.0,
                    y: 200.0,
                    radius: 37.5,
                },
            ],
        }];
        (classes, images)
    }

    #[test]
    fn round_trip_keeps_every_circle_exactly() {
        let (classes, images) = sample();
        let doc = coco(&images, &classes);
        let text = serde_json::to_string(&doc).unwrap();
        let back: Value = serde_json::from_str(&text).unwrap();
        let (names, imgs) = read_coco(&back).unwrap();
        assert_eq!(names, classes);
        assert_eq!(imgs, images);
    }

    #[test]
    fn polygon_keypoint_and_area_describe_the_circle() {
        let (classes, images) = sample();
        let doc = coco(&images, &classes);
        let a = &doc["annotations"][0];
        assert_eq!(a["category_id"], 2);
        assert_eq!(a["keypoints"][0].as_f64().unwrap(), 100.25);
        let poly = a["segmentation"][0].as_array().unwrap();
        assert_eq!(poly.len(), 2 * POLYGON_SIDES);
        for p in poly.chunks(2) {
            let (px, py) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            let d = ((px - 100.25).powi(2) + (py - 50.5).powi(2)).sqrt();
            assert!((d - 37.5).abs() < 0.02, "{d}");
        }
        // A tool that drops our `circle` field still gives the circle back from keypoint + area.
        let mut stripped = doc.clone();
        for a in stripped["annotations"].as_array_mut().unwrap() {
            a.as_object_mut().unwrap().remove("circle");
        }
        let (_, imgs) = read_coco(&stripped).unwrap();
        assert!((imgs[0].circles[0].radius - 37.5).abs() < 1e-3);
        assert!(read_coco(&json!({"images": []})).is_err());
    }
}
