-- Indexes for a run's summary and the dashboard, so they stay cheap on long
-- runs: the best completed trial (the run summary's `best_reward`, the
-- dashboard's run overview) is the first entry of the first index instead of
-- a scan of every completed trial; the late tells (the summary's count, the
-- dashboard's list of recent ones) are the few entries of the second; the
-- success rate averages the third, which holds only the tells that carried a
-- success flag, without reading their rows.

CREATE INDEX trials_completed_by_reward
    ON trials(run_id, reward DESC, id) WHERE state = 'completed';
CREATE INDEX trials_late_by_time
    ON trials(run_id, completed_at, id) WHERE state = 'completed' AND late = 1;
CREATE INDEX trials_completed_success
    ON trials(run_id, success) WHERE state = 'completed' AND success IS NOT NULL;
