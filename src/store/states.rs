//! The closed sets of strings the store keeps in TEXT columns (label states, model states,
//! run statuses, origins, image sources), as Rust enums. A string in the database that no
//! variant matches decodes to an error (`StoreError::Db` at the caller), never a panic.
//! Both backends keep them as text (SQLite `TEXT`, PostgreSQL `text`), with the same CHECKs.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use sqlx::encode::IsNull;
use sqlx::error::BoxDynError;
use sqlx::postgres::{PgArgumentBuffer, PgTypeInfo, PgValueRef, Postgres};
use sqlx::sqlite::{Sqlite, SqliteArgumentsBuffer, SqliteTypeInfo, SqliteValueRef};
use sqlx::{Decode, Encode, Type};

/// A string that names no variant of the enum it was parsed into.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownState {
    pub what: &'static str,
    pub value: String,
}

impl fmt::Display for UnknownState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "'{}' is not a known {}", self.value, self.what)
    }
}

impl std::error::Error for UnknownState {}

macro_rules! text_enum {
    ($(#[$meta:meta])* $name:ident, $what:literal { $($(#[$vmeta:meta])* $variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "lowercase")]
        pub enum $name {
            $($(#[$vmeta])* $variant),+
        }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl FromStr for $name {
            type Err = UnknownState;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($text => Ok($name::$variant),)+
                    _ => Err(UnknownState { what: $what, value: s.to_string() }),
                }
            }
        }

        impl Type<Sqlite> for $name {
            fn type_info() -> SqliteTypeInfo {
                <&str as Type<Sqlite>>::type_info()
            }

            fn compatible(ty: &SqliteTypeInfo) -> bool {
                <&str as Type<Sqlite>>::compatible(ty)
            }
        }

        impl Encode<'_, Sqlite> for $name {
            fn encode_by_ref(&self, buf: &mut SqliteArgumentsBuffer) -> Result<IsNull, BoxDynError> {
                <&str as Encode<'_, Sqlite>>::encode(self.as_str(), buf)
            }
        }

        impl<'r> Decode<'r, Sqlite> for $name {
            fn decode(value: SqliteValueRef<'r>) -> Result<Self, BoxDynError> {
                let text = <&str as Decode<'r, Sqlite>>::decode(value)?;
                Ok(text.parse::<$name>()?)
            }
        }

        impl Type<Postgres> for $name {
            fn type_info() -> PgTypeInfo {
                <&str as Type<Postgres>>::type_info()
            }

            fn compatible(ty: &PgTypeInfo) -> bool {
                <&str as Type<Postgres>>::compatible(ty)
            }
        }

        impl Encode<'_, Postgres> for $name {
            fn encode_by_ref(&self, buf: &mut PgArgumentBuffer) -> Result<IsNull, BoxDynError> {
                <&str as Encode<'_, Postgres>>::encode(self.as_str(), buf)
            }
        }

        impl<'r> Decode<'r, Postgres> for $name {
            fn decode(value: PgValueRef<'r>) -> Result<Self, BoxDynError> {
                let text = <&str as Decode<'r, Postgres>>::decode(value)?;
                Ok(text.parse::<$name>()?)
            }
        }
    };
}

text_enum!(
    /// How far a frame's labels are trusted.
    LabelState, "label state" {
        /// No labels yet (or explicitly cleared).
        None => "none",
        /// Labels exist but no person has confirmed them (model predictions, or work in progress).
        Draft => "draft",
        /// A person said these labels are right; the model never overwrites them.
        Confirmed => "confirmed",
    }
);

text_enum!(
    /// Where a model is in its life: trained, serving, replaced, or refused by the gate.
    ModelState, "model state" {
        Candidate => "candidate",
        Active => "active",
        Retired => "retired",
        Rejected => "rejected",
    }
);

text_enum!(
    /// The status of a training run.
    RunStatus, "run status" {
        /// Waiting for a plant's worker to claim it (shared PostgreSQL stores only).
        Queued => "queued",
        Running => "running",
        Finished => "finished",
        Failed => "failed",
        Cancelled => "cancelled",
        /// The process died while the run was `running` (found on the next start).
        Interrupted => "interrupted",
    }
);

text_enum!(
    /// Who made a change: the front end or job it came from. Labels accept every origin but
    /// `engine`; events accept all.
    Origin, "origin" {
        Web => "web",
        Tui => "tui",
        Import => "import",
        Synth => "synth",
        /// A model's prediction (draft labels).
        Model => "model",
        Cli => "cli",
        /// needle itself: the background job runner, startup recovery, pruning.
        Engine => "engine",
    }
);

text_enum!(
    /// Where an image came from.
    ImageSource, "image source" {
        Camera => "camera",
        Import => "import",
        Synth => "synth",
        Upload => "upload",
    }
);

impl Origin {
    /// Whether a label may carry this origin (the `labels.origin` CHECK of the schema).
    pub fn is_label_origin(self) -> bool {
        self != Origin::Engine
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_unknown() {
        for s in LabelState::ALL {
            assert_eq!(s.as_str().parse::<LabelState>().unwrap(), *s);
        }
        for s in ModelState::ALL {
            assert_eq!(s.as_str().parse::<ModelState>().unwrap(), *s);
        }
        for s in RunStatus::ALL {
            assert_eq!(s.as_str().parse::<RunStatus>().unwrap(), *s);
        }
        for s in Origin::ALL {
            assert_eq!(s.as_str().parse::<Origin>().unwrap(), *s);
        }
        for s in ImageSource::ALL {
            assert_eq!(s.as_str().parse::<ImageSource>().unwrap(), *s);
        }
        let err = "Active".parse::<ModelState>().unwrap_err();
        assert_eq!(err.to_string(), "'Active' is not a known model state");
        assert_eq!(
            serde_json::to_string(&LabelState::Confirmed).unwrap(),
            "\"confirmed\""
        );
    }
}
