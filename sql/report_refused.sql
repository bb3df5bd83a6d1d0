-- Report query: the capture folders of one night refused at planning (a name that is not allowed, a link
-- leaving the captures), from the refused_folders view (02_summaries.sql): the report's banner names them.
-- TEMP table macro, see report_sub_regions.sql.
-- Parameters: p_night DATE.
CREATE OR REPLACE TEMP MACRO report_refused(p_night) AS TABLE
SELECT folder, reason
FROM refused_folders
WHERE date = p_night
ORDER BY folder;
