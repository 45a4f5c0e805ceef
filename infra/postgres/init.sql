-- Run by the postgres image on its first start (empty data volume): the MLflow database
-- (POSTGRES_DB) exists already; Optuna's studies get their own.
CREATE DATABASE optuna OWNER aegis;
