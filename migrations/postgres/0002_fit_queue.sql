-- Fits as a work queue shared by every instance on the database: the same
-- columns, checks and indexes as SQLite's migration 0008 (migrations/0008_fit_queue.sql).
-- A `queued` row carries everything its fit reads (models.fit_json: margin,
-- seed and the demonstration set as of queue time); an instance claims it with
-- `SELECT … FOR UPDATE SKIP LOCKED` (`fitting`, lease owner and expiry, one more
-- attempt), extends the lease while it fits, and any instance re-queues a row
-- whose lease lapsed (the database's clock decides) or fails it after too many
-- attempts.
--
-- Rows left queued or fitting by a binary before this migration carry no fit
-- plan: they fail, as a SQLite start-up of that binary failed them.
UPDATE models
   SET status = 'failed', error = 'the server stopped during the fit; create the model again'
 WHERE status IN ('queued', 'fitting');
UPDATE perception_models
   SET status = 'failed', error = 'the server stopped during the fit; create the model again'
 WHERE status IN ('queued', 'fitting');

ALTER TABLE models
    ADD COLUMN fit_json TEXT CHECK (fit_json IS NULL OR json_valid(fit_json)),
    ADD COLUMN lease_owner TEXT CHECK ((lease_owner IS NOT NULL) = (status = 'fitting')),
    ADD COLUMN lease_expires_at TEXT CHECK ((lease_expires_at IS NOT NULL) = (status = 'fitting')),
    ADD COLUMN attempts BIGINT NOT NULL DEFAULT 0 CHECK (attempts >= 0);

ALTER TABLE perception_models
    ADD COLUMN lease_owner TEXT CHECK ((lease_owner IS NOT NULL) = (status = 'fitting')),
    ADD COLUMN lease_expires_at TEXT CHECK ((lease_expires_at IS NOT NULL) = (status = 'fitting')),
    ADD COLUMN attempts BIGINT NOT NULL DEFAULT 0 CHECK (attempts >= 0);

CREATE INDEX models_unfinished ON models(status, id) WHERE status IN ('queued', 'fitting');
CREATE INDEX perception_models_unfinished ON perception_models(status, id)
    WHERE status IN ('queued', 'fitting');
