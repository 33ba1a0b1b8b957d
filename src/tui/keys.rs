//! Keys (and clicks) to [`Action`]s. Which action a key means depends on the screen and
//! the mode (a question, the help, typing a name), which this reads from the app; it
//! changes nothing.

use ratatui::crossterm::event::{
    Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers, MouseButton, MouseEventKind,
};

use super::app::{Action, App, BoxMode, Screen};

/// The action of a terminal event, if it means one.
pub fn action(app: &App, ev: &Event) -> Option<Action> {
    match ev {
        Event::Key(k) if k.kind != KeyEventKind::Release => key(app, k),
        Event::Resize(w, h) => Some(Action::Resize(*w, *h)),
        Event::Mouse(m) if matches!(m.kind, MouseEventKind::Down(MouseButton::Left)) => {
            Some(Action::Click(m.column, m.row))
        }
        _ => None,
    }
}

fn arrow(code: KeyCode) -> Option<(i32, i32)> {
    match code {
        KeyCode::Left => Some((-1, 0)),
        KeyCode::Right => Some((1, 0)),
        KeyCode::Up => Some((0, -1)),
        KeyCode::Down => Some((0, 1)),
        _ => None,
    }
}

pub fn key(app: &App, k: &KeyEvent) -> Option<Action> {
    let ctrl = k.modifiers.contains(KeyModifiers::CONTROL);
    let shift = k.modifiers.contains(KeyModifiers::SHIFT);
    if ctrl && matches!(k.code, KeyCode::Char('c') | KeyCode::Char('C')) {
        return Some(Action::ForceQuit);
    }
    if app.confirm.is_some() {
        return match k.code {
            KeyCode::Char('y') | KeyCode::Char('Y') | KeyCode::Enter => Some(Action::Yes),
            KeyCode::Char('n') | KeyCode::Char('N') | KeyCode::Esc => Some(Action::No),
            _ => None,
        };
    }
    // An alert goes with Enter or Esc; every other key does what it always does.
    if app.alert.is_some() && matches!(k.code, KeyCode::Enter | KeyCode::Esc) {
        return Some(Action::Dismiss);
    }
    if app.help {
        return match k.code {
            KeyCode::Char('q') => Some(Action::Quit),
            _ => Some(Action::ToggleHelp),
        };
    }
    // Typing a class name: every printable key is text.
    if app.screen == Screen::Capture && app.capture.as_ref().is_some_and(|c| c.naming.is_some()) {
        return match k.code {
            KeyCode::Enter => Some(Action::Submit),
            KeyCode::Esc => Some(Action::Cancel),
            KeyCode::Backspace => Some(Action::Backspace),
            KeyCode::Char(c) if !ctrl => Some(Action::TypeChar(c)),
            _ => None,
        };
    }
    // Anywhere.
    match k.code {
        KeyCode::Char('q') => return Some(Action::Quit),
        KeyCode::Char('?') => return Some(Action::ToggleHelp),
        KeyCode::Esc => return Some(Action::Cancel),
        KeyCode::Char(c @ '1'..='5') => {
            return Some(Action::Show(Screen::ALL[(c as u8 - b'1') as usize]))
        }
        _ => {}
    }
    match app.screen {
        Screen::Live => match k.code {
            KeyCode::Char('k') | KeyCode::Char(' ') => Some(Action::KeepFrame),
            KeyCode::Char('c') => Some(Action::StartCapture),
            KeyCode::Char('f') => Some(Action::ToggleFreeze),
            KeyCode::Char('n') => Some(Action::StepFrame),
            KeyCode::Char(']') => Some(Action::NudgeThreshold(1)),
            KeyCode::Char('[') => Some(Action::NudgeThreshold(-1)),
            KeyCode::Up => Some(Action::CyclePrototype(-1)),
            KeyCode::Down => Some(Action::CyclePrototype(1)),
            _ => None,
        },
        Screen::Capture => {
            if let Some((dx, dy)) = arrow(k.code) {
                let mode = app.capture.as_ref().map(|c| c.mode);
                return Some(if mode == Some(BoxMode::Size) {
                    Action::SizeBox {
                        dw: dx,
                        dh: -dy,
                        big: shift,
                    }
                } else {
                    Action::MoveBox { dx, dy, big: shift }
                });
            }
            match k.code {
                KeyCode::Tab | KeyCode::BackTab | KeyCode::Char('m') => Some(Action::ToggleBoxMode),
                KeyCode::Char('p') => Some(Action::NextProposal),
                KeyCode::Char('+') | KeyCode::Char('=') => Some(Action::SizeBox {
                    dw: 1,
                    dh: 1,
                    big: shift,
                }),
                KeyCode::Char('-') => Some(Action::SizeBox {
                    dw: -1,
                    dh: -1,
                    big: false,
                }),
                KeyCode::Enter => Some(Action::Submit),
                KeyCode::Char('c') => Some(Action::StartCapture),
                _ => None,
            }
        }
        Screen::Labels => {
            if let Some((dx, dy)) = arrow(k.code) {
                return Some(Action::MoveCircle { dx, dy, big: shift });
            }
            match k.code {
                KeyCode::Char('n') | KeyCode::PageDown => Some(Action::NextFrame),
                KeyCode::Char('p') | KeyCode::PageUp => Some(Action::PrevFrame),
                KeyCode::Tab => Some(Action::CycleCircle(1)),
                KeyCode::BackTab => Some(Action::CycleCircle(-1)),
                KeyCode::Char('+') | KeyCode::Char('=') => Some(Action::SizeCircle(1)),
                KeyCode::Char('-') => Some(Action::SizeCircle(-1)),
                KeyCode::Char('a') | KeyCode::Insert => Some(Action::AddCircle),
                KeyCode::Char('d') | KeyCode::Delete | KeyCode::Backspace => {
                    Some(Action::DeleteCircle)
                }
                KeyCode::Char('c') => Some(Action::CycleClass),
                KeyCode::Enter => Some(Action::ConfirmLabels),
                KeyCode::Char('u') | KeyCode::Char('z') => Some(Action::Undo),
                KeyCode::Char('r') => Some(Action::Reload),
                _ => None,
            }
        }
        Screen::Training => match k.code {
            KeyCode::Char('t') => Some(Action::StartTraining),
            KeyCode::Char('x') => Some(Action::CancelTraining),
            KeyCode::Char('+') | KeyCode::Char('=') => Some(Action::AdjustIterations(1)),
            KeyCode::Char('-') => Some(Action::AdjustIterations(-1)),
            _ => None,
        },
        Screen::Models => match k.code {
            KeyCode::Up => Some(Action::SelectModel(-1)),
            KeyCode::Down => Some(Action::SelectModel(1)),
            KeyCode::Char('p') => Some(Action::Promote),
            KeyCode::Char('b') => Some(Action::Rollback),
            KeyCode::Char('r') => Some(Action::Reload),
            _ => None,
        },
    }
}
