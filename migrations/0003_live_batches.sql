-- telearm schema, version 3: a staging table for live batches (server/src/writer.rs).
--
-- Every acknowledged batch is first appended here, to a table with no index: an insert
-- touches only the table's last pages, so a commit that acknowledges batches of hundreds of
-- sessions writes a few pages instead of one primary-key index leaf per session. About once
-- a second the server moves the rows into session_chunks, sorted by session, and empties
-- this table. Reads of a session look in both tables. Portable SQL, like 0001 (no primary
-- key: SQLite's implicit rowid keeps appends at the end; PostgreSQL appends to a heap).

CREATE TABLE live_batches (
    session_id   TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    seq          INTEGER NOT NULL,
    t_first_us   INTEGER NOT NULL,
    t_last_us    INTEGER NOT NULL,
    n_samples    INTEGER NOT NULL,
    data         BLOB NOT NULL
);

-- When an ended session's batch chunks were merged into deflated chunks (and its ROM
-- computed). The merge runs in the background after the end is acknowledged; sessions
-- ended but not merged when the server stopped are merged at its next start.
ALTER TABLE sessions ADD COLUMN chunks_merged_at_ms INTEGER;
-- Sessions ended before version 3 were merged at their end.
UPDATE sessions SET chunks_merged_at_ms = ended_at_ms WHERE ended_at_ms IS NOT NULL;
