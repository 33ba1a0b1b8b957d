//! Flows through `App::update` on the training screen: a run's start, progress, outcome and cancel.

use super::*;
use crate::store::Origin;
use crate::train::TrainEvent;
use crate::tui::tests::{app, status};

#[test]
fn training_start_progress_outcome_and_cancel() {
    let mut a = app();
    a.update(Action::Show(Screen::Training));
    a.update(Action::AdjustIterations(1));
    a.update(Action::AdjustIterations(-1));
    assert!(matches!(
        a.update(Action::StartTraining)[..],
        [Effect::StartTraining { iterations: 4000 }]
    ));
    // Not twice.
    assert!(a.update(Action::StartTraining).is_empty());
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobStarted {
        run_id: 8,
        iterations: 4000,
        resumed: false,
        origin: Origin::Tui,
    })));
    for i in 1..=3u64 {
        a.update(Action::Msg(Msg::Engine(EngineEvent::Training {
            run_id: 8,
            progress: TrainEvent::Iteration {
                iteration: i * 100,
                total: 4000,
                losses: [Some(1.0 / i as f32), Some(0.5), None, Some(f32::NAN)],
                weights: [1.0; 4],
                total_loss: 1.0,
                similarity_loss: None,
                pickup_px: 3.0,
                iterations_per_second: 2.5,
                eta_seconds: 1500.0,
            },
        })));
    }
    let t = &a.training;
    assert!(t.running);
    assert_eq!((t.iteration, t.total), (300, 4000));
    assert_eq!(t.losses[0].len(), 3);
    assert_eq!(t.losses[2].len(), 0);
    assert_eq!(t.losses[3].len(), 0, "NaN losses are not plotted");

    a.update(Action::CancelTraining);
    assert_eq!(a.confirm, Some(Confirm::CancelTraining));
    assert!(matches!(
        a.update(Action::Yes)[..],
        [Effect::CancelTraining]
    ));

    a.update(Action::Msg(Msg::Engine(EngineEvent::JobFinished {
        run_id: 8,
        model_id: 4,
        seconds: 1600.0,
    })));
    a.update(Action::Msg(Msg::Engine(EngineEvent::Judged {
        model_id: 4,
        candidate_score: Some(0.61),
        active_score: Some(0.55),
        candidate_metrics: Some(serde_json::json!({"accuracy": 0.61, "switch": 0.7})),
        active_metrics: Some(serde_json::json!({"accuracy": 0.55, "switch": 0.4})),
        validation_frames: 6,
    })));
    let fx = a.update(Action::Msg(Msg::Engine(EngineEvent::Promoted {
        model_id: 4,
        previous: Some(3),
        reason: "it scored 0.61".into(),
        origin: Origin::Engine,
    })));
    assert!(matches!(fx[..], [Effect::LoadModels]));
    let o = a.training.outcome.clone().unwrap();
    assert_eq!(o.promoted, Some(true));
    assert_eq!(
        (o.candidate_score, o.active_score),
        (Some(0.61), Some(0.55))
    );
    assert_eq!(o.previous, Some(3));
    assert_eq!(a.models.active, Some(4));
    assert!(!a.training.running);

    // A rejected run.
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobStarted {
        run_id: 9,
        iterations: 500,
        resumed: false,
        origin: Origin::Web,
    })));
    assert!(a.training.outcome.is_none());
    a.update(Action::Msg(Msg::Engine(EngineEvent::JobFinished {
        run_id: 9,
        model_id: 5,
        seconds: 10.0,
    })));
    a.update(Action::Msg(Msg::Engine(EngineEvent::Rejected {
        model_id: 5,
        reason: "it scored 0.2, below".into(),
    })));
    assert_eq!(a.training.outcome.as_ref().unwrap().promoted, Some(false));
    assert!(status(&a).contains("rejected"));
}

#[test]
fn a_failed_start_and_a_cancel_without_a_run() {
    let mut a = app();
    a.update(Action::StartTraining);
    a.update(Action::Msg(Msg::Failed {
        what: "training".into(),
        error: "there are no confirmed labels".into(),
    }));
    assert!(!a.training.starting);
    assert!(status(&a).contains("no confirmed labels"));
    assert!(a.update(Action::CancelTraining).is_empty());
    assert!(a.confirm.is_none());
    for _ in 0..300 {
        a.update(Action::AdjustIterations(1));
    }
    assert_eq!(a.training.iterations, 100_000);
}
