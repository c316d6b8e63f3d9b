-- Latent models: the list of kinds leaves the schema (the core's table of latent
-- kinds is the one list, so a new kind needs no migration), and a fitted state
-- carries the version of its format. States stored before versions existed are
-- version 1, the format this migration was written for.
--
-- SQLite cannot alter a CHECK, so the table is rebuilt. Migrations run inside a
-- transaction, where foreign keys cannot be switched off, and renaming a table
-- rewrites the references to it (`runs.model_id`). So the rows are copied aside,
-- the table is dropped and created again under its name, and the rows go back:
-- with the checks deferred to the commit, the runs that lose their model at the
-- drop have it again when its row is reinserted.
PRAGMA defer_foreign_keys = ON;
CREATE TABLE models_before_0004 AS SELECT * FROM models;
DROP TABLE models;

CREATE TABLE models (
    id                   INTEGER PRIMARY KEY,
    task_id              INTEGER NOT NULL REFERENCES tasks(id) ON DELETE CASCADE,
    kind                 TEXT    NOT NULL CHECK (length(kind) BETWEEN 1 AND 64),
    latent_dim           INTEGER NOT NULL CHECK (latent_dim > 0),
    settings_json        TEXT    NOT NULL CHECK (json_valid(settings_json)),
    status               TEXT    NOT NULL CHECK (status IN ('queued', 'fitting', 'ready', 'failed')),
    error                TEXT,
    log_likelihood       REAL             CHECK (log_likelihood IS NULL OR abs(log_likelihood) <= 1.7976931348623157e308),
    iterations           INTEGER NOT NULL DEFAULT 0,
    fit_ms               INTEGER,
    state_json           TEXT             CHECK (state_json IS NULL OR json_valid(state_json)),
    state_format_version INTEGER          CHECK ((state_json IS NULL) = (state_format_version IS NULL)
                                                 AND (state_format_version IS NULL OR state_format_version > 0)),
    created_at           TEXT    NOT NULL,
    updated_at           TEXT    NOT NULL
) STRICT;

INSERT INTO models (id, task_id, kind, latent_dim, settings_json, status, error, log_likelihood,
                    iterations, fit_ms, state_json, state_format_version, created_at, updated_at)
SELECT id, task_id, kind, latent_dim, settings_json, status, error, log_likelihood,
       iterations, fit_ms, state_json, CASE WHEN state_json IS NULL THEN NULL ELSE 1 END,
       created_at, updated_at
FROM models_before_0004;

DROP TABLE models_before_0004;
CREATE INDEX models_by_task ON models(task_id, id);
