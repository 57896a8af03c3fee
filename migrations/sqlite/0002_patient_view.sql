-- telearm schema, version 2: the patient view (docs/web.md, "Patient view links").
-- A physician of the care team creates a link for a patient; the link's token is the
-- credential (256 random bits, only its SHA-256 is stored), it expires and can be revoked.
-- Opening the link exchanges it for a browser session scoped to that one patient; every
-- request re-checks that the link is neither revoked nor expired, so revoking a link ends
-- its sessions at once. Portable SQL, like 0001.

CREATE TABLE patient_view_links (
    id               TEXT PRIMARY KEY,
    patient_id       TEXT NOT NULL REFERENCES patients(id) ON DELETE CASCADE,
    token_hash       TEXT NOT NULL UNIQUE,  -- SHA-256 of the link token
    created_by       TEXT NOT NULL REFERENCES users(id),
    created_at_ms    INTEGER NOT NULL,
    expires_at_ms    INTEGER NOT NULL,
    revoked_at_ms    INTEGER,
    last_used_at_ms  INTEGER
);
CREATE INDEX patient_view_links_patient ON patient_view_links(patient_id);

-- Browser sessions opened with a link (SHA-256 of the cookie value).
CREATE TABLE patient_view_sessions (
    token_hash     TEXT PRIMARY KEY,
    link_id        TEXT NOT NULL REFERENCES patient_view_links(id) ON DELETE CASCADE,
    created_at_ms  INTEGER NOT NULL,
    expires_at_ms  INTEGER NOT NULL
);
CREATE INDEX patient_view_sessions_link ON patient_view_sessions(link_id);
