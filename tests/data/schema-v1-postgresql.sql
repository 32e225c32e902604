-- The version-1 schema of aectl as PostgreSQL DDL, compiled from aectl/db.py at schema 1
-- (the tables that tests/data/schema-v1.sqlite holds): the upgrade test builds a v1 database from it.

CREATE TABLE configs (
	id VARCHAR(16) NOT NULL, 
	agent VARCHAR(64) NOT NULL, 
	env VARCHAR(64) NOT NULL, 
	spec TEXT NOT NULL, 
	PRIMARY KEY (id)
);

CREATE INDEX ix_configs_agent ON configs (agent);

CREATE INDEX ix_configs_env ON configs (env);

CREATE TABLE schema_info (
	key VARCHAR(64) NOT NULL, 
	value TEXT NOT NULL, 
	PRIMARY KEY (key)
);

CREATE TABLE sweeps (
	id SERIAL NOT NULL, 
	name VARCHAR(200) NOT NULL, 
	description TEXT NOT NULL, 
	source TEXT NOT NULL, 
	spec TEXT NOT NULL, 
	scale TEXT NOT NULL, 
	created_at FLOAT NOT NULL, 
	PRIMARY KEY (id), 
	UNIQUE (name)
);

CREATE TABLE jobs (
	id SERIAL NOT NULL, 
	config_id VARCHAR(16) NOT NULL, 
	seed INTEGER NOT NULL, 
	state VARCHAR(16) NOT NULL, 
	attempts INTEGER NOT NULL, 
	worker VARCHAR(200), 
	lease_expires FLOAT, 
	created_at FLOAT NOT NULL, 
	started_at FLOAT, 
	finished_at FLOAT, 
	error TEXT, 
	PRIMARY KEY (id), 
	UNIQUE (config_id, seed), 
	FOREIGN KEY(config_id) REFERENCES configs (id)
);

CREATE INDEX ix_jobs_claim ON jobs (state, seed, id);

CREATE TABLE sweep_members (
	sweep_id INTEGER NOT NULL, 
	config_id VARCHAR(16) NOT NULL, 
	label VARCHAR(200) NOT NULL, 
	runs INTEGER NOT NULL, 
	PRIMARY KEY (sweep_id, config_id, label), 
	FOREIGN KEY(sweep_id) REFERENCES sweeps (id) ON DELETE CASCADE, 
	FOREIGN KEY(config_id) REFERENCES configs (id)
);

CREATE TABLE evaluations (
	job_id INTEGER NOT NULL, 
	idx INTEGER NOT NULL, 
	step INTEGER NOT NULL, 
	mean FLOAT, 
	std FLOAT, 
	PRIMARY KEY (job_id, idx), 
	FOREIGN KEY(job_id) REFERENCES jobs (id) ON DELETE CASCADE
);

CREATE TABLE results (
	job_id INTEGER NOT NULL, 
	score FLOAT, 
	last_half FLOAT, 
	final FLOAT, 
	diverged BOOLEAN NOT NULL, 
	num_evals INTEGER NOT NULL, 
	steps INTEGER NOT NULL, 
	wall_time FLOAT NOT NULL, 
	steps_per_s FLOAT NOT NULL, 
	episode_returns BYTEA NOT NULL, 
	episode_lengths BYTEA NOT NULL, 
	provenance TEXT NOT NULL, 
	PRIMARY KEY (job_id), 
	FOREIGN KEY(job_id) REFERENCES jobs (id) ON DELETE CASCADE
);
