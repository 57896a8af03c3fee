-- The physician's trunk-compensation threshold per plan item (issue 16): the trunk angle,
-- degrees, from which a repetition of that exercise counts as compensated. NULL: the
-- analysis's default (10 deg, telearm-exercise quality).
ALTER TABLE prescription_items ADD COLUMN trunk_threshold_deg REAL;
