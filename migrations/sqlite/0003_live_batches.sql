-- telearm schema, version 3: staging tables for live batches (server/src/writer.rs).
--
-- Every acknowledged batch is first appended to one of two staging tables, which have no
-- index: an insert touches only the table's last pages, so a commit that acknowledges
-- batches of hundreds of sessions writes a few pages instead of one primary-key index leaf
-- per session. About once a second the server switches new batches to the other table,
-- encodes the rows of the previous one into one chunk per run of consecutive batches of a
-- session, inserts those into session_chunks and empties the table. Reads of a session look
-- in all three tables. Portable SQL, like 0001 (no primary key: SQLite's implicit rowid
-- keeps appends at the end; PostgreSQL appends to a heap).

CREATE TABLE live_batches_a (
    session_id   TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    seq          INTEGER NOT NULL,
    t_first_us   INTEGER NOT NULL,
    t_last_us    INTEGER NOT NULL,
    n_samples    INTEGER NOT NULL,
    data         BLOB NOT NULL
);

CREATE TABLE live_batches_b (
    session_id   TEXT NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    seq          INTEGER NOT NULL,
    t_first_us   INTEGER NOT NULL,
    t_last_us    INTEGER NOT NULL,
    n_samples    INTEGER NOT NULL,
    data         BLOB NOT NULL
);

-- The sample count of each batch seq_first..=seq_last of a chunk that holds several
-- (unsigned LEB128 varints, server/src/chunk.rs), so that a resent batch is compared with
-- exactly the batch stored under its seq. NULL for one-batch chunks, and for chunks merged
-- before version 3 (a resend is then a duplicate when its times lie within the chunk's).
ALTER TABLE session_chunks ADD COLUMN batch_sizes BLOB;

-- When an ended session's chunks were merged into deflated chunks (and its ROM computed).
-- The merge runs in the background after the end is acknowledged; sessions ended but not
-- merged when the server stopped are merged at its next start.
ALTER TABLE sessions ADD COLUMN chunks_merged_at_ms INTEGER;
-- Sessions ended before version 3 were merged at their end.
UPDATE sessions SET chunks_merged_at_ms = ended_at_ms WHERE ended_at_ms IS NOT NULL;
