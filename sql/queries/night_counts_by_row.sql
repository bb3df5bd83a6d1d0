-- The fruit counted per row and quality on one night (the nightly flow's summary table).
-- Parameter 1: the night, DATE.
SELECT row, quality_name, sum(count)::BIGINT AS n, min(quality) AS q
FROM counts
WHERE date = $1::DATE
GROUP BY row, quality_name
ORDER BY row, q;
