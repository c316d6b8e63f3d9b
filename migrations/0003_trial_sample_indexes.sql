-- Indexes for the samples an optimiser update reads, so a tell stays O(log N)
-- in the run's length: the count and the first λ of one generation (C-CMA-ES),
-- and the most recent completed trials (the REPS family and C-MORE). Without
-- them both scanned every completed trial of the run on every tell.

CREATE INDEX trials_completed_by_generation
    ON trials(run_id, generation, completed_at, id) WHERE state = 'completed';
CREATE INDEX trials_completed_by_time
    ON trials(run_id, completed_at, id) WHERE state = 'completed';
