-- The initial schema of the workspace store. Migrations are append-only: never edit this
-- file once released; add 0002_... instead.
-- Times are INTEGER unix milliseconds. State columns are TEXT, checked here so that a bug in
-- any writer fails loudly instead of storing a state the Rust enums cannot read back.

CREATE TABLE images (
    id             INTEGER PRIMARY KEY,
    sha256         TEXT    NOT NULL UNIQUE,
    file           TEXT    NOT NULL,
    width          INTEGER NOT NULL CHECK (width > 0),
    height         INTEGER NOT NULL CHECK (height > 0),
    has_depth      INTEGER NOT NULL DEFAULT 0 CHECK (has_depth IN (0, 1)),
    depth_file     TEXT,
    source         TEXT    NOT NULL CHECK (source IN ('camera', 'import', 'synth', 'upload')),
    created_at     INTEGER NOT NULL,
    label_state    TEXT    NOT NULL DEFAULT 'none'
                           CHECK (label_state IN ('none', 'draft', 'confirmed')),
    labels_version INTEGER NOT NULL DEFAULT 0,
    confidence     REAL,
    draft_model_id INTEGER REFERENCES models (id) ON DELETE SET NULL
);
CREATE INDEX images_label_state ON images (label_state, id);
CREATE INDEX images_confidence ON images (confidence);

CREATE TABLE classes (
    id                 INTEGER PRIMARY KEY,
    -- NOCASE: "motor" and "Motor" are the same part.
    name               TEXT    NOT NULL UNIQUE COLLATE NOCASE,
    prototype_image_id INTEGER REFERENCES images (id) ON DELETE SET NULL,
    created_at         INTEGER NOT NULL
);

CREATE TABLE labels (
    id         INTEGER PRIMARY KEY,
    image_id   INTEGER NOT NULL REFERENCES images (id) ON DELETE CASCADE,
    class_id   INTEGER NOT NULL REFERENCES classes (id),
    x          REAL    NOT NULL,
    y          REAL    NOT NULL,
    radius     REAL    NOT NULL CHECK (radius > 0),
    version    INTEGER NOT NULL DEFAULT 1,
    updated_at INTEGER NOT NULL,
    origin     TEXT    NOT NULL
                       CHECK (origin IN ('web', 'tui', 'import', 'synth', 'model', 'cli'))
);
CREATE INDEX labels_image ON labels (image_id);
CREATE INDEX labels_class ON labels (class_id, image_id);

CREATE TABLE models (
    id              INTEGER PRIMARY KEY,
    file            TEXT    NOT NULL,
    sha256          TEXT    NOT NULL,
    preset          TEXT    NOT NULL CHECK (json_valid(preset)),
    classes         TEXT    NOT NULL CHECK (json_valid(classes)),
    metrics         TEXT    NOT NULL CHECK (json_valid(metrics)),
    created_at      INTEGER NOT NULL,
    state           TEXT    NOT NULL DEFAULT 'candidate'
                            CHECK (state IN ('candidate', 'active', 'retired', 'rejected')),
    reason          TEXT,
    training_run_id INTEGER REFERENCES training_runs (id) ON DELETE SET NULL
);
-- At most one active model, whatever the code does.
CREATE UNIQUE INDEX models_one_active ON models (state) WHERE state = 'active';

CREATE TABLE training_runs (
    id               INTEGER PRIMARY KEY,
    status           TEXT    NOT NULL
                             CHECK (status IN ('running', 'finished', 'failed', 'cancelled',
                                               'interrupted')),
    iterations_done  INTEGER NOT NULL DEFAULT 0,
    iterations_total INTEGER NOT NULL CHECK (iterations_total >= 0),
    config           TEXT    NOT NULL CHECK (json_valid(config)),
    checkpoint_dir   TEXT    NOT NULL,
    started_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL,
    finished_at      INTEGER,
    seconds          REAL    NOT NULL DEFAULT 0,
    error            TEXT,
    model_id         INTEGER REFERENCES models (id) ON DELETE SET NULL
);
-- One background training job at a time, whatever the code does.
CREATE UNIQUE INDEX training_runs_one_running ON training_runs (status) WHERE status = 'running';

CREATE TABLE events (
    id      INTEGER PRIMARY KEY AUTOINCREMENT,
    at      INTEGER NOT NULL,
    kind    TEXT    NOT NULL,
    origin  TEXT    NOT NULL,
    subject TEXT    NOT NULL,
    detail  TEXT    NOT NULL DEFAULT '{}' CHECK (json_valid(detail))
);

-- The audit log is append-only: a row once written is never changed or removed.
CREATE TRIGGER events_no_update BEFORE UPDATE ON events
BEGIN
    SELECT RAISE(ABORT, 'the event log is append-only');
END;
CREATE TRIGGER events_no_delete BEFORE DELETE ON events
BEGIN
    SELECT RAISE(ABORT, 'the event log is append-only');
END;
