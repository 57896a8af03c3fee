-- telearm schema, version 7: magnetic-trust spans (protocol version 4): each period in which
-- a sensor's magnetic field was not trusted, as the agent reported it (docs/server.md,
-- "Magnetic trust"). Times on the session clock, microseconds.
CREATE TABLE session_field_spans (
    session_id              TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    span_index              INTEGER NOT NULL,
    segment                 TEXT NOT NULL CHECK (segment IN ('thorax', 'upper_arm', 'forearm', 'hand')),
    kind                    TEXT NOT NULL CHECK (kind IN ('rejected', 'bent')),
    start_us                INTEGER NOT NULL,
    end_us                  INTEGER NOT NULL,
    peak_heading_sigma_deg  REAL NOT NULL,
    peak_correction_deg     REAL,
    PRIMARY KEY (session_id, span_index)
);

-- Cached results predate the field report: computed afresh.
DELETE FROM session_results;
