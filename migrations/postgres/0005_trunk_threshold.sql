-- PostgreSQL's copy of migrations/sqlite/0005_trunk_threshold.sql: the same tables, columns, keys and
-- constraints; BIGINT, DOUBLE PRECISION and BYTEA for SQLite's INTEGER, REAL and BLOB
-- (server/src/store/backend.rs). Keep the two in step.
-- The physician's trunk-compensation threshold per plan item (issue 16): the trunk angle,
-- degrees, from which a repetition of that exercise counts as compensated. NULL: the
-- analysis's default (10 deg, telearm-exercise quality).
ALTER TABLE prescription_items ADD COLUMN trunk_threshold_deg DOUBLE PRECISION;
