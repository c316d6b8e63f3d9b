-- Bearer tokens. Only the SHA-256 of a token is stored (64 lowercase hex
-- characters); the token itself is printed once by `apprentice token create`.
-- While any row has revoked_at IS NULL, every /v1 request needs a valid token.

CREATE TABLE tokens (
    id          INTEGER PRIMARY KEY,
    hash        TEXT    NOT NULL UNIQUE CHECK (length(hash) = 64 AND hash NOT GLOB '*[^0-9a-f]*'),
    role        TEXT    NOT NULL CHECK (role IN ('admin', 'worker')),
    run_id      INTEGER          REFERENCES runs(id) ON DELETE CASCADE,
    name        TEXT             CHECK (name IS NULL OR length(name) BETWEEN 1 AND 200),
    created_at  TEXT    NOT NULL,
    revoked_at  TEXT,
    CHECK (run_id IS NULL OR role = 'worker')
) STRICT;
CREATE INDEX tokens_active ON tokens(id) WHERE revoked_at IS NULL;
