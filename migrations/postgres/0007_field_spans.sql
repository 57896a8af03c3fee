-- PostgreSQL's copy of migrations/sqlite/0007_field_spans.sql: the same tables, columns, keys and
-- constraints; BIGINT, DOUBLE PRECISION and BYTEA for SQLite's INTEGER, REAL and BLOB
-- (server/src/store/backend.rs). Keep the two in step.
-- telearm schema, version 7: magnetic-trust spans (protocol version 4): each period in which
-- a sensor's magnetic field was not trusted, as the agent reported it (docs/server.md,
-- "Magnetic trust"). Times on the session clock, microseconds.
CREATE TABLE session_field_spans (
    session_id              TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    span_index              BIGINT NOT NULL,
    segment                 TEXT NOT NULL CHECK (segment IN ('thorax', 'upper_arm', 'forearm', 'hand')),
    kind                    TEXT NOT NULL CHECK (kind IN ('rejected', 'bent')),
    start_us                BIGINT NOT NULL,
    end_us                  BIGINT NOT NULL,
    peak_heading_sigma_deg  DOUBLE PRECISION NOT NULL,
    peak_correction_deg     DOUBLE PRECISION,
    PRIMARY KEY (session_id, span_index)
);

-- Cached results predate the field report: computed afresh.
DELETE FROM session_results;
