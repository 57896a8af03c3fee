-- PostgreSQL's copy of migrations/sqlite/0008_agent_protocol.sql: the same tables, columns, keys and
-- constraints; BIGINT, DOUBLE PRECISION and BYTEA for SQLite's INTEGER, REAL and BLOB
-- (server/src/store/backend.rs). Keep the two in step.
-- telearm schema, version 8: the protocol version the agent's hello announced when it
-- started the session (NULL for sessions stored before this version). It says whether the
-- agent could report magnetic-trust spans (protocol version 4 and later), so that the
-- field report can tell "none happened" from "not measured" (docs/server.md).
ALTER TABLE sessions ADD COLUMN agent_protocol BIGINT;

-- Cached results predate the field report's `measured`: computed afresh.
DELETE FROM session_results;
