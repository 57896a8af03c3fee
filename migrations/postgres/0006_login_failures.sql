-- PostgreSQL's copy of migrations/sqlite/0006_login_failures.sql: the same tables, columns, keys and
-- constraints; BIGINT, DOUBLE PRECISION and BYTEA for SQLite's INTEGER, REAL and BLOB
-- (server/src/store/backend.rs). Keep the two in step.
-- telearm schema, version 6: failed logins are counted in the database, so that every
-- server instance of a clinic sees the same count (docs/server.md, "Several instances").
-- One row per failure and key: 'u:' + the lower-case user name, 'a:' + the client address.
CREATE TABLE login_failures (
    key    TEXT NOT NULL,
    at_ms  BIGINT NOT NULL
);
CREATE INDEX login_failures_key ON login_failures(key, at_ms);
CREATE INDEX login_failures_at ON login_failures(at_ms);
