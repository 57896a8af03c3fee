-- PostgreSQL's copy of migrations/sqlite/0004_exercises.sql: the same tables, columns, keys and
-- constraints; BIGINT, DOUBLE PRECISION and BYTEA for SQLite's INTEGER, REAL and BLOB
-- (server/src/store/backend.rs). Keep the two in step.
-- telearm schema, version 4: the exercise as the unit (docs/server.md, "Sets, goals and
-- progress"). Plans of exercises, sessions made of sets, pain, clinical context and
-- QuickDASH. Portable SQL, like 0001.

-- A prescription is a plan: an ordered list of items. The older columns `exercises`,
-- `target_repetitions` and the table `prescription_targets` stay for prescriptions written
-- before; the server fills their items from them at start-up (store.rs,
-- carry_forward_prescriptions), so that every prescription has items.
CREATE TABLE prescription_items (
    prescription_id  TEXT NOT NULL REFERENCES prescriptions(id) ON DELETE CASCADE,
    position         BIGINT NOT NULL,      -- 0-based order in the plan
    exercise         TEXT NOT NULL,         -- catalogue id (telearm-exercise)
    side             TEXT NOT NULL CHECK (side IN ('left', 'right')),
    sets             BIGINT NOT NULL,
    repetitions      BIGINT NOT NULL,      -- per set
    goal_deg         DOUBLE PRECISION NOT NULL,         -- end-range goal (amplitude in the exercise's direction)
    tolerance_deg    DOUBLE PRECISION NOT NULL,
    hold_s           DOUBLE PRECISION,                  -- hold at end range, optional
    rest_s           DOUBLE PRECISION NOT NULL,         -- rest between sets
    PRIMARY KEY (prescription_id, position)
);
ALTER TABLE prescriptions ADD COLUMN start_date TEXT;  -- YYYY-MM-DD (UTC), NULL = created_at

-- The sets of a session. `marked`: the agent sent its start and end (protocol 3);
-- `migrated`: a session recorded before version 4, taken as one set of its exercise over
-- the whole session (end_us NULL = to the session's last sample). A marked set without
-- end_us was not finished (the session ended or the agent stopped inside it).
CREATE TABLE session_sets (
    session_id           TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    set_index            BIGINT NOT NULL,
    exercise             TEXT NOT NULL,
    side                 TEXT NOT NULL CHECK (side IN ('left', 'right')),
    source               TEXT NOT NULL CHECK (source IN ('marked', 'migrated')),
    start_us             BIGINT NOT NULL,
    end_us               BIGINT,
    prescription_id      TEXT,
    item_index           BIGINT,
    set_number           BIGINT,
    planned_sets         BIGINT,
    planned_repetitions  BIGINT,
    goal_deg             DOUBLE PRECISION,
    tolerance_deg        DOUBLE PRECISION,
    agent_repetitions    BIGINT,            -- the agent's live count, from the set end
    PRIMARY KEY (session_id, set_index)
);

-- Pain (numeric rating scale 0-10) before and after a session, from the patient.
ALTER TABLE sessions ADD COLUMN pain_before BIGINT;
ALTER TABLE sessions ADD COLUMN pain_after BIGINT;

-- Clinical context.
ALTER TABLE patients ADD COLUMN diagnosis TEXT NOT NULL DEFAULT '';
ALTER TABLE patients ADD COLUMN icd10 TEXT;
ALTER TABLE patients ADD COLUMN affected_side TEXT;
ALTER TABLE patients ADD COLUMN dominant_side TEXT;
ALTER TABLE patients ADD COLUMN language TEXT NOT NULL DEFAULT 'en';

CREATE TABLE patient_notes (
    id             TEXT PRIMARY KEY,
    patient_id     TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    author_id      TEXT NOT NULL REFERENCES users(id),
    created_at_ms  BIGINT NOT NULL,
    body           TEXT NOT NULL
);
CREATE INDEX patient_notes_patient ON patient_notes(patient_id, created_at_ms);

-- QuickDASH answers (JSON array of 11 numbers 1..5 or null) and their score (0..100).
CREATE TABLE quickdash_responses (
    id              TEXT PRIMARY KEY,
    patient_id      TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    answered_at_ms  BIGINT NOT NULL,
    answers         TEXT NOT NULL,
    score           DOUBLE PRECISION NOT NULL
);
CREATE INDEX quickdash_patient ON quickdash_responses(patient_id, answered_at_ms);

-- Sessions recorded before version 4 become one set of their exercise (the names the
-- simulator and earlier agents used for the functional tasks are mapped to the catalogue).
INSERT INTO session_sets (session_id, set_index, exercise, side, source, start_us, end_us)
SELECT id, 0,
       CASE exercise WHEN 'drink' THEN 'hand_to_mouth' WHEN 'reach' THEN 'reach_forward' ELSE exercise END,
       side, 'migrated', 0, NULL
FROM sessions
WHERE exercise IN ('shoulder_flexion', 'shoulder_extension', 'shoulder_abduction',
                   'shoulder_rotation', 'elbow_flexion', 'forearm_pronation', 'wrist_flexion',
                   'wrist_deviation', 'hand_to_mouth', 'reach_forward', 'drink', 'reach');

-- Their cached results predate sets: computed afresh.
DELETE FROM session_results;
