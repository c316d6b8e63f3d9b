-- The two functions the checks call, `json_valid` and `is_finite`, in
-- PL/pgSQL instead of SQL, with the same results. PostgreSQL inlines a SQL
-- function into every expression that calls it, and it prepares a table's
-- CHECK expressions anew for each statement that writes the table, so each
-- write parsed and analysed the function bodies once per check (five on
-- `trials`): the checks took a quarter of the database's CPU in the ask + tell
-- loop, half of it preparing those bodies. A PL/pgSQL body is compiled once
-- per session. Constraints refer to a function by its
-- identity, so they keep their definitions and take the new bodies as they are.
CREATE OR REPLACE FUNCTION json_valid(text) RETURNS boolean
    LANGUAGE plpgsql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ BEGIN RETURN $1::json IS NOT NULL; END $$;

CREATE OR REPLACE FUNCTION is_finite(double precision) RETURNS boolean
    LANGUAGE plpgsql IMMUTABLE STRICT PARALLEL SAFE
    AS $$ BEGIN RETURN abs($1) <= 1.7976931348623157e308; END $$;
