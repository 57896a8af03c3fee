-- PostgreSQL's counterpart of migrations/sqlite/0009_chunk_cascade.sql (the same schema
-- version; the two are kept in step, server/src/store/backend.rs).
-- telearm schema, version 9: `session_chunks` keeps its sessions' rows deleted with them
-- through a trigger instead of a foreign key. A foreign key is checked on every inserted
-- chunk (a query and a row lock on the session per row): a bulk insert of 100 000 chunk
-- rows took 2.4-3.0 s with it and 0.9-1.4 s without, and at 1000 agents PostgreSQL's and
-- HAProxy's CPU fell by 12-36 points without it (docs/server.md, "PostgreSQL, several instances,
-- HAProxy"). Chunks are only ever written by the ingest writer, for a session it has
-- read from `sessions`, and nothing in the server deletes sessions, so the check guarded
-- nothing the writer does not already. What the key's ON DELETE CASCADE did (an operator
-- deleting a patient or a session by hand) the trigger still does. Unlike the key, it
-- cannot refuse chunks of a session deleted while its agent still uploads: delete
-- sessions once they have ended.
ALTER TABLE session_chunks DROP CONSTRAINT session_chunks_session_id_fkey;

CREATE FUNCTION telearm_delete_session_chunks() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    DELETE FROM session_chunks WHERE session_id = OLD.id;
    RETURN OLD;
END
$$;

CREATE TRIGGER sessions_delete_chunks AFTER DELETE ON sessions
    FOR EACH ROW EXECUTE FUNCTION telearm_delete_session_chunks();
