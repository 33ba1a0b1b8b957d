//! Flows through `App::update` on the models screen: promoting and rolling back, only after a yes.

use super::*;
use crate::store::ModelState;
use crate::tui::tests::{app, model, status};

#[test]
fn models_promote_and_roll_back_only_after_a_yes() {
    let mut a = app();
    a.update(Action::Show(Screen::Models));
    a.update(Action::Msg(Msg::Models {
        rows: vec![
            model(3, ModelState::Candidate),
            model(2, ModelState::Active),
            model(1, ModelState::Retired),
            model(0, ModelState::Rejected),
        ],
        active: Some(2),
        bundled: false,
    }));
    // A candidate can be promoted, not rolled back to.
    assert!(a.update(Action::Rollback).is_empty());
    assert!(a.confirm.is_none());
    assert!(status(&a).contains("only a retired"));
    a.update(Action::Promote);
    assert_eq!(a.confirm, Some(Confirm::Promote(3)));
    // Other keys wait for the answer.
    assert!(a.update(Action::SelectModel(1)).is_empty());
    assert_eq!(a.models.selected, 0);
    assert!(matches!(a.update(Action::Yes)[..], [Effect::Promote(3)]));

    a.update(Action::SelectModel(1));
    a.update(Action::Promote);
    assert!(status(&a).contains("already active"));
    a.update(Action::SelectModel(1));
    a.update(Action::Rollback);
    assert_eq!(a.confirm, Some(Confirm::Rollback(1)));
    assert!(a.update(Action::No).is_empty());
    assert!(a.confirm.is_none());
    a.update(Action::SelectModel(5));
    assert_eq!(a.models.selected, 3);
    a.update(Action::Promote);
    assert!(status(&a).contains("rejected"));
    // A refresh keeps the selected model selected.
    a.update(Action::Msg(Msg::Models {
        rows: vec![
            model(4, ModelState::Candidate),
            model(0, ModelState::Rejected),
        ],
        active: Some(2),
        bundled: false,
    }));
    assert_eq!(a.models.selected, 1);
}
