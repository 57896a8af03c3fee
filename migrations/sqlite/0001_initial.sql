-- telearm schema, version 1.
-- Portable SQL on purpose (a PostgreSQL backend is planned): TEXT ids (UUIDs), INTEGER
-- Unix milliseconds, REAL, BLOB (BYTEA there). No SQLite-only types or functions.

CREATE TABLE users (
    id             TEXT PRIMARY KEY,
    username       TEXT NOT NULL UNIQUE,
    display_name   TEXT NOT NULL,
    role           TEXT NOT NULL CHECK (role IN ('physician', 'admin')),
    password_hash  TEXT NOT NULL,           -- argon2id PHC string
    created_at_ms  INTEGER NOT NULL
);

-- Browser login sessions. Only a SHA-256 of the cookie value is stored.
CREATE TABLE web_sessions (
    token_hash     TEXT PRIMARY KEY,
    user_id        TEXT NOT NULL REFERENCES users(id) ON DELETE CASCADE,
    csrf_token     TEXT NOT NULL,
    created_at_ms  INTEGER NOT NULL,
    expires_at_ms  INTEGER NOT NULL
);
CREATE INDEX web_sessions_user ON web_sessions(user_id);

CREATE TABLE patients (
    id             TEXT PRIMARY KEY,
    display_name   TEXT NOT NULL,
    birth_year     INTEGER,
    notes          TEXT NOT NULL DEFAULT '',
    created_at_ms  INTEGER NOT NULL
);

-- Which physicians care for which patient (authorisation rests on this table).
CREATE TABLE care_team (
    patient_id     TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    user_id        TEXT NOT NULL REFERENCES users(id) ON DELETE CASCADE,
    PRIMARY KEY (patient_id, user_id)
);
CREATE INDEX care_team_user ON care_team(user_id);

-- One-time pairing codes (SHA-256 of the canonical code).
CREATE TABLE pairing_codes (
    code_hash      TEXT PRIMARY KEY,
    patient_id     TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    created_by     TEXT NOT NULL REFERENCES users(id),
    created_at_ms  INTEGER NOT NULL,
    expires_at_ms  INTEGER NOT NULL,
    used_at_ms     INTEGER
);

CREATE TABLE devices (
    id             TEXT PRIMARY KEY,
    patient_id     TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    name           TEXT NOT NULL,
    token_hash     TEXT NOT NULL UNIQUE,    -- SHA-256 of the bearer token
    created_at_ms  INTEGER NOT NULL,
    revoked_at_ms  INTEGER
);
CREATE INDEX devices_patient ON devices(patient_id);

CREATE TABLE prescriptions (
    id                  TEXT PRIMARY KEY,
    patient_id          TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    created_by          TEXT NOT NULL REFERENCES users(id),
    created_at_ms       INTEGER NOT NULL,
    exercises           TEXT NOT NULL,      -- JSON array of exercise names
    target_repetitions  INTEGER NOT NULL,
    sessions_per_week   INTEGER NOT NULL
);
CREATE INDEX prescriptions_patient ON prescriptions(patient_id, created_at_ms);

CREATE TABLE prescription_targets (
    prescription_id  TEXT NOT NULL REFERENCES prescriptions(id) ON DELETE CASCADE,
    joint            TEXT NOT NULL,
    min_deg          REAL NOT NULL,
    max_deg          REAL NOT NULL,
    PRIMARY KEY (prescription_id, joint)
);

CREATE TABLE sessions (
    id                   TEXT PRIMARY KEY,  -- made by the agent
    patient_id           TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    device_id            TEXT NOT NULL REFERENCES devices(id),
    side                 TEXT NOT NULL CHECK (side IN ('left', 'right')),
    exercise             TEXT NOT NULL,
    started_at_ms        INTEGER NOT NULL,
    ended_at_ms          INTEGER,
    sample_rate_hz       REAL NOT NULL,
    calibration_quality  REAL NOT NULL
);
CREATE INDEX sessions_patient ON sessions(patient_id, started_at_ms);

-- The sample stream in compact chunks (format in server/src/chunk.rs). A chunk holds the
-- batches seq_first..=seq_last (one batch while a session is live; merged at its end).
CREATE TABLE session_chunks (
    session_id   TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    seq_first    INTEGER NOT NULL,
    seq_last     INTEGER NOT NULL,
    t_first_us   INTEGER NOT NULL,
    t_last_us    INTEGER NOT NULL,
    n_samples    INTEGER NOT NULL,
    data         BLOB NOT NULL,
    PRIMARY KEY (session_id, seq_first)
);

-- Computed results of ended sessions (JSON of the ROM report), recomputed on demand.
CREATE TABLE session_results (
    session_id     TEXT PRIMARY KEY REFERENCES sessions(id) ON DELETE CASCADE,
    computed_at_ms INTEGER NOT NULL,
    result_json    TEXT NOT NULL
);

-- Who viewed or exported which patient's data.
CREATE TABLE audit_log (
    id          INTEGER PRIMARY KEY,
    at_ms       INTEGER NOT NULL,
    user_id     TEXT NOT NULL,
    action      TEXT NOT NULL,
    patient_id  TEXT,
    session_id  TEXT,
    detail      TEXT NOT NULL DEFAULT ''
);
CREATE INDEX audit_log_at ON audit_log(at_ms);
