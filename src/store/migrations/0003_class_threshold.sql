-- A confidence threshold per class, set by the operator (the terminal app's live screen,
-- the web page's slider, PUT /api/classes/{id}/threshold): an instance is reported when its
-- score is above it. NULL: the engine's default. Numbered after the lease epoch (0002).
ALTER TABLE classes ADD COLUMN threshold REAL
    CHECK (threshold IS NULL OR (threshold >= 0.0 AND threshold < 1.0));
