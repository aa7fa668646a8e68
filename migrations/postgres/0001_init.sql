-- dexopt schema v1 (Postgres). Keep in step with ../sqlite/0001_init.sql.
CREATE TABLE runs (
    id BIGSERIAL PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    settings TEXT NOT NULL,
    status TEXT NOT NULL,
    error TEXT,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);

CREATE TABLE anatomies (
    hash TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    blob BYTEA NOT NULL,
    created_ms BIGINT NOT NULL
);

CREATE TABLE evaluations (
    id BIGSERIAL PRIMARY KEY,
    run_id BIGINT NOT NULL REFERENCES runs (id),
    iteration BIGINT NOT NULL,
    candidate BIGINT NOT NULL,
    design_key TEXT NOT NULL,
    anatomy_hash TEXT NOT NULL,
    budget BIGINT NOT NULL,
    seed BIGINT NOT NULL,
    d1 DOUBLE PRECISION NOT NULL,
    d2 DOUBLE PRECISION NOT NULL,
    d3 DOUBLE PRECISION NOT NULL,
    rvdsa_sr DOUBLE PRECISION NOT NULL,
    voxel_coverage DOUBLE PRECISION NOT NULL,
    left_rvdsa_sr DOUBLE PRECISION NOT NULL,
    right_rvdsa_sr DOUBLE PRECISION NOT NULL,
    left_voxel DOUBLE PRECISION NOT NULL,
    right_voxel DOUBLE PRECISION NOT NULL,
    speculative BOOLEAN NOT NULL,
    worker TEXT NOT NULL,
    elapsed_s DOUBLE PRECISION NOT NULL,
    result TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    UNIQUE (run_id, iteration, design_key, anatomy_hash)
);

CREATE INDEX evaluations_run ON evaluations (run_id, iteration);

CREATE TABLE iterations (
    run_id BIGINT NOT NULL REFERENCES runs (id),
    iteration BIGINT NOT NULL,
    c1 DOUBLE PRECISION NOT NULL,
    c2 DOUBLE PRECISION NOT NULL,
    c3 DOUBLE PRECISION NOT NULL,
    objective DOUBLE PRECISION NOT NULL,
    accepted BOOLEAN NOT NULL,
    x1 DOUBLE PRECISION NOT NULL,
    x2 DOUBLE PRECISION NOT NULL,
    x3 DOUBLE PRECISION NOT NULL,
    current_objective DOUBLE PRECISION NOT NULL,
    b1 DOUBLE PRECISION NOT NULL,
    b2 DOUBLE PRECISION NOT NULL,
    b3 DOUBLE PRECISION NOT NULL,
    best_objective DOUBLE PRECISION NOT NULL,
    budget BIGINT NOT NULL,
    temperature DOUBLE PRECISION NOT NULL,
    acceptance_temperature DOUBLE PRECISION NOT NULL,
    state TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    PRIMARY KEY (run_id, iteration)
);
