//! The HTML pages: askama templates in `templates/` (auto-escaped; no `|safe` on anything
//! from a user), each a thin shell whose script in `static/` talks to the JSON API.

use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{FromRequest, Path, Request, State};
use axum::http::header;
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Form, Router};
use serde::Deserialize;

use super::api::{class_list, ClassJson, FrameQuery};
use super::conn::Peer;
use super::error::{parse_id, ApiQuery};
use super::security::{session_clear_cookie, session_cookie, session_set_cookie};
use super::{ApiError, AppState};
use crate::store::{ImageOrder, LabelState};

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/", get(|| async { Redirect::to("/frames") }))
        .route("/frames", get(frames))
        .route("/frames/{id}", get(editor))
        .route("/live", get(live))
        .route("/prototypes", get(prototypes))
        .route("/training", get(training))
        .route("/models", get(models))
        .route(
            "/login",
            get(login_form)
                .post(login)
                // A guessing script gets a burst of five tries, then one every three seconds.
                .layer(super::security::login_limiter(
                    5,
                    std::time::Duration::from_secs(3),
                )),
        )
        .route("/logout", post(logout))
}

/// One thumbnail of the frames page.
pub struct FrameCard {
    pub id: i64,
    pub state: String,
    pub confidence: String,
    pub size: String,
}

pub struct Choice {
    pub value: String,
    pub label: String,
    pub selected: bool,
}

#[derive(Template, WebTemplate)]
#[template(path = "frames.html")]
pub struct FramesPage {
    pub nav: &'static str,
    pub frames: Vec<FrameCard>,
    pub states: Vec<Choice>,
    pub classes: Vec<Choice>,
    pub orders: Vec<Choice>,
    pub query: String,
}

#[derive(Template, WebTemplate)]
#[template(path = "editor.html")]
pub struct EditorPage {
    pub nav: &'static str,
    pub id: i64,
    pub width: i64,
    pub height: i64,
    pub prev: String,
    pub next: String,
    pub query: String,
    pub classes: Vec<ClassJson>,
}

#[derive(Template, WebTemplate)]
#[template(path = "live.html")]
pub struct LivePage {
    pub nav: &'static str,
    pub classes: Vec<ClassJson>,
}

#[derive(Template, WebTemplate)]
#[template(path = "prototypes.html")]
pub struct PrototypesPage {
    pub nav: &'static str,
    pub classes: Vec<ClassJson>,
}

#[derive(Template, WebTemplate)]
#[template(path = "training.html")]
pub struct TrainingPage {
    pub nav: &'static str,
}

#[derive(Template, WebTemplate)]
#[template(path = "models.html")]
pub struct ModelsPage {
    pub nav: &'static str,
}

#[derive(Template, WebTemplate)]
#[template(path = "login.html")]
pub struct LoginPage {
    pub nav: &'static str,
    pub failed: bool,
}

/// The filter as a query string of validated values only (safe to put into links).
fn query_string(q: &FrameQuery) -> Result<String, ApiError> {
    let f = q.filter()?;
    let mut parts = Vec::new();
    if let Some(s) = f.label_state {
        parts.push(format!("state={s}"));
    }
    if let Some(c) = f.class_id {
        parts.push(format!("class_id={c}"));
    }
    match f.order {
        ImageOrder::Id => {}
        ImageOrder::IdDesc => parts.push("order=id_desc".into()),
        ImageOrder::ConfidenceAsc => parts.push("order=confidence".into()),
    }
    Ok(parts.join("&"))
}

async fn frames(
    State(s): State<AppState>,
    ApiQuery(q): ApiQuery<FrameQuery>,
) -> Result<FramesPage, ApiError> {
    let filter = q.filter()?;
    let rows = s.engine.store().list_images(&filter).await?;
    let frames = rows
        .into_iter()
        .map(|r| FrameCard {
            id: r.id,
            state: r.label_state.to_string(),
            confidence: r
                .confidence
                .map(|c| format!("{:.0} %", c * 100.0))
                .unwrap_or_default(),
            size: format!("{}x{}", r.width, r.height),
        })
        .collect();
    let mut states = vec![Choice {
        value: String::new(),
        label: "any state".into(),
        selected: filter.label_state.is_none(),
    }];
    for st in LabelState::ALL {
        states.push(Choice {
            value: st.to_string(),
            label: match st {
                LabelState::None => "unlabeled".into(),
                LabelState::Draft => "draft (model)".into(),
                LabelState::Confirmed => "confirmed".into(),
            },
            selected: filter.label_state == Some(*st),
        });
    }
    let mut classes = vec![Choice {
        value: String::new(),
        label: "any class".into(),
        selected: filter.class_id.is_none(),
    }];
    for c in s.engine.store().classes().await? {
        classes.push(Choice {
            value: c.id.to_string(),
            selected: filter.class_id == Some(c.id),
            label: c.name,
        });
    }
    let orders = [
        (ImageOrder::Id, "id", "oldest first"),
        (ImageOrder::IdDesc, "id_desc", "newest first"),
        (
            ImageOrder::ConfidenceAsc,
            "confidence",
            "least confident first",
        ),
    ]
    .into_iter()
    .map(|(o, v, l)| Choice {
        value: v.into(),
        label: l.into(),
        selected: filter.order == o,
    })
    .collect();
    Ok(FramesPage {
        nav: "frames",
        frames,
        states,
        classes,
        orders,
        query: query_string(&q)?,
    })
}

async fn editor(
    State(s): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(q): ApiQuery<FrameQuery>,
) -> Result<EditorPage, ApiError> {
    let id = parse_id("frame", &id)?;
    let row = s.engine.store().image(id).await?;
    let mut filter = q.filter()?;
    filter.limit = Some(5000);
    filter.offset = 0;
    let ids: Vec<i64> = s
        .engine
        .store()
        .list_images(&filter)
        .await?
        .iter()
        .map(|r| r.id)
        .collect();
    let (prev, next) = match ids.iter().position(|&i| i == id) {
        Some(p) => (
            p.checked_sub(1).map(|i| ids[i].to_string()),
            ids.get(p + 1).map(|i| i.to_string()),
        ),
        None => (None, None),
    };
    Ok(EditorPage {
        nav: "frames",
        id,
        width: row.width,
        height: row.height,
        prev: prev.unwrap_or_default(),
        next: next.unwrap_or_default(),
        query: query_string(&q)?,
        classes: class_list(&s).await?,
    })
}

async fn live(State(s): State<AppState>) -> Result<LivePage, ApiError> {
    Ok(LivePage {
        nav: "live",
        classes: class_list(&s).await?,
    })
}

async fn prototypes(State(s): State<AppState>) -> Result<PrototypesPage, ApiError> {
    Ok(PrototypesPage {
        nav: "prototypes",
        classes: class_list(&s).await?,
    })
}

async fn training() -> TrainingPage {
    TrainingPage { nav: "training" }
}

async fn models() -> ModelsPage {
    ModelsPage { nav: "models" }
}

async fn login_form(State(s): State<AppState>) -> Response {
    if !s.security.token_required() {
        return Redirect::to("/").into_response();
    }
    LoginPage {
        nav: "",
        failed: false,
    }
    .into_response()
}

#[derive(Deserialize)]
struct LoginForm {
    token: String,
}

/// The login form: the token, read within the body timeout, exchanged for a session.
async fn login(State(s): State<AppState>, req: Request) -> Response {
    if !s.security.token_required() {
        return Redirect::to("/").into_response();
    }
    let secure = s
        .security
        .is_https(req.headers(), req.extensions().get::<Peer>());
    let f = match tokio::time::timeout(s.body_timeout, Form::<LoginForm>::from_request(req, &s))
        .await
    {
        Ok(Ok(Form(f))) => f,
        Ok(Err(e)) => {
            return ApiError::new(e.status(), "the login form is not valid").into_response()
        }
        Err(_) => return super::error::body_timeout().into_response(),
    };
    let token = f.token.trim();
    if s.security.token_matches(token) {
        let id = match s.security.sessions.create() {
            Ok(id) => id,
            Err(e) => return e.into_response(),
        };
        let mut r = Redirect::to("/frames").into_response();
        let cookie = session_set_cookie(&id, s.security.sessions.ttl(), secure);
        if let Ok(v) = cookie.parse() {
            r.headers_mut().insert(header::SET_COOKIE, v);
        }
        return r;
    }
    let mut r = LoginPage {
        nav: "",
        failed: true,
    }
    .into_response();
    *r.status_mut() = axum::http::StatusCode::UNAUTHORIZED;
    r
}

/// Ends the session of the request's cookie (if any) and clears the cookie.
async fn logout(State(s): State<AppState>, req: Request) -> Response {
    if let Some(id) = session_cookie(req.headers()) {
        s.security.sessions.end(id);
    }
    let secure = s
        .security
        .is_https(req.headers(), req.extensions().get::<Peer>());
    let mut r = Redirect::to("/login").into_response();
    if let Ok(v) = session_clear_cookie(secure).parse() {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}
