-- Perception coupled to a motion library: a demonstration may carry an image
-- (JSON {height, width, channels, pixels}, checked by the service), and a
-- perception model maps a task's images to the latent points (library weights)
-- of one of its ready latent models. Its status goes queued → fitting → ready
-- (with the fitted state and the summary) or failed (with the reason).
ALTER TABLE demonstrations ADD COLUMN image_json TEXT
    CHECK (image_json IS NULL OR json_valid(image_json));

CREATE TABLE perception_models (
    id            INTEGER PRIMARY KEY,
    task_id       INTEGER NOT NULL REFERENCES tasks(id) ON DELETE CASCADE,
    model_id      INTEGER NOT NULL REFERENCES models(id) ON DELETE CASCADE,
    settings_json TEXT    NOT NULL CHECK (json_valid(settings_json)),
    seed          INTEGER NOT NULL CHECK (seed >= 0),
    status        TEXT    NOT NULL CHECK (status IN ('queued', 'fitting', 'ready', 'failed')),
    error         TEXT,
    fit_ms        INTEGER,
    summary_json  TEXT             CHECK (summary_json IS NULL OR json_valid(summary_json)),
    state_json    TEXT             CHECK (state_json IS NULL OR json_valid(state_json)),
    created_at    TEXT    NOT NULL,
    updated_at    TEXT    NOT NULL,
    CHECK ((status = 'ready') = (state_json IS NOT NULL AND summary_json IS NOT NULL))
) STRICT;
CREATE INDEX perception_models_by_model ON perception_models(model_id, id);
