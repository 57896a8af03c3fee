-- telearm schema, version 9: on PostgreSQL `session_chunks` loses its foreign key to
-- `sessions` and a trigger deletes a session's chunks with it
-- (migrations/postgres/0009_chunk_cascade.sql: the key's per-row check was a large part
-- of PostgreSQL's work per stored chunk). SQLite keeps the key: its check is one index probe
-- inside the same process, and dropping it would rebuild the largest table. Nothing
-- changes here; the file keeps the two backends' schema versions equal.
SELECT 1;
