-- Paired demonstrations across embodiments: a demonstration may name the
-- demonstration of another task (its source, e.g. the human's) that shows the
-- same motion. Shared GPLVMs pair a task's demonstrations with their sources.
-- A source that is deleted (with its task) leaves the demonstration unpaired.
ALTER TABLE demonstrations
    ADD COLUMN source_demonstration_id INTEGER REFERENCES demonstrations(id) ON DELETE SET NULL;
