//! Tests of the procedural kinds: pure functions of the id, sane geometry, every family,
//! plausible sizes, variety.

use super::*;

#[test]
fn a_kind_is_a_pure_function_of_its_id() {
    for id in [0, 1, 42, 3999, 99_999] {
        let (a, b) = (kind(id), kind(id));
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        assert_eq!(a.name(), format!("p{id:05}"));
        assert_eq!(a.variant(1), b.variant(1));
        assert_ne!(a.variant(1), a.variant(2));
    }
    assert_ne!(format!("{:?}", kind(7)), format!("{:?}", kind(8)));
}

#[test]
fn outlines_stay_in_their_box_with_a_solid_sane_interior() {
    for id in 0..600 {
        let k = kind(id);
        let [hu, hv] = k.half;
        for &(u, v) in &[
            (hu + 0.6, 0.0),
            (0.0, hv + 0.6),
            (-hu - 0.6, hv),
            (hu, -hv - 0.6),
            (-hu - 0.6, -hv - 0.6),
        ] {
            assert!(k.outline(u, v) > 0.0, "kind {id} ({}) at {u} {v}", k.style);
        }
        let mut inside = 0;
        for i in -20..=20 {
            for j in -20..=20 {
                let (u, v) = (hu * i as f32 / 20.0, hv * j as f32 / 20.0);
                if let Some(s) = k.eval(u, v, 0.5) {
                    if s.sd < 0.0 {
                        inside += 1;
                        assert!(
                            s.height > 0.0 && s.height <= k.top + 0.05,
                            "kind {id} ({}) height {} top {}",
                            k.style,
                            s.height,
                            k.top
                        );
                        let n2: f32 = s.n.iter().map(|x| x * x).sum();
                        assert!(
                            (n2 - 1.0).abs() < 0.05 && s.n[2] > 0.0,
                            "kind {id} {:?}",
                            s.n
                        );
                        assert!(s.shade.is_finite() && (0.0..2.0).contains(&s.shade));
                    }
                }
            }
        }
        assert!(
            inside > 25,
            "kind {id} ({}) has {inside} inside points",
            k.style
        );
    }
}

#[test]
fn every_family_appears_in_plausible_sizes_with_many_styles() {
    let mut families = std::collections::BTreeMap::new();
    let mut styles = std::collections::BTreeSet::new();
    for id in 0..4000 {
        let k = kind(id);
        *families.entry(k.family).or_insert(0) += 1;
        styles.insert((k.family, k.style));
        let longest = 2.0 * k.half[0].max(k.half[1]);
        assert!(
            (14.0..=126.0).contains(&longest),
            "kind {id} ({}) is {longest} mm long",
            k.style
        );
        for m in [k.palette.main, k.palette.second, k.palette.deco] {
            assert!(m.albedo.iter().all(|c| (0.0..=1.0).contains(c)));
        }
    }
    assert_eq!(families.len(), Family::ALL.len(), "{families:?}");
    assert!(families.values().all(|&n| n > 250), "{families:?}");
    assert!(styles.len() >= 55, "{} styles: {styles:?}", styles.len());
}
