-- Fits (latent and perception models) become a work queue any server instance
-- on the database may run: a `queued` row carries everything its fit reads
-- (models.fit_json: margin, seed and the demonstration set as of queue time;
-- a perception model's data is fixed by its ready latent model), an instance
-- claims it (`fitting`, with its lease owner and expiry, one more attempt),
-- extends the lease while it fits, and any instance re-queues a row whose lease
-- lapsed, or fails it after too many attempts.
--
-- Rows left queued or fitting by a binary before this migration carry no fit
-- plan, so they fail as the start-up of that binary would have failed them.
UPDATE models
   SET status = 'failed', error = 'the server stopped during the fit; create the model again'
 WHERE status IN ('queued', 'fitting');
UPDATE perception_models
   SET status = 'failed', error = 'the server stopped during the fit; create the model again'
 WHERE status IN ('queued', 'fitting');

ALTER TABLE models ADD COLUMN fit_json TEXT
    CHECK (fit_json IS NULL OR json_valid(fit_json));
ALTER TABLE models ADD COLUMN lease_owner TEXT
    CHECK ((lease_owner IS NOT NULL) = (status = 'fitting'));
ALTER TABLE models ADD COLUMN lease_expires_at TEXT
    CHECK ((lease_expires_at IS NOT NULL) = (status = 'fitting'));
ALTER TABLE models ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0
    CHECK (attempts >= 0);

ALTER TABLE perception_models ADD COLUMN lease_owner TEXT
    CHECK ((lease_owner IS NOT NULL) = (status = 'fitting'));
ALTER TABLE perception_models ADD COLUMN lease_expires_at TEXT
    CHECK ((lease_expires_at IS NOT NULL) = (status = 'fitting'));
ALTER TABLE perception_models ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0
    CHECK (attempts >= 0);

-- The queue's scans: the oldest queued row, the fitting rows whose lease lapsed.
CREATE INDEX models_unfinished ON models(status, id) WHERE status IN ('queued', 'fitting');
CREATE INDEX perception_models_unfinished ON perception_models(status, id)
    WHERE status IN ('queued', 'fitting');
