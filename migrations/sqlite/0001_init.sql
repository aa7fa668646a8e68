-- dexopt schema v1 (SQLite). Keep in step with ../postgres/0001_init.sql.
CREATE TABLE runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    settings TEXT NOT NULL,
    status TEXT NOT NULL,
    error TEXT,
    created_ms INTEGER NOT NULL,
    updated_ms INTEGER NOT NULL
);

CREATE TABLE anatomies (
    hash TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    blob BLOB NOT NULL,
    created_ms INTEGER NOT NULL
);

CREATE TABLE evaluations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs (id),
    iteration INTEGER NOT NULL,
    candidate INTEGER NOT NULL,
    design_key TEXT NOT NULL,
    anatomy_hash TEXT NOT NULL,
    budget INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    d1 REAL NOT NULL,
    d2 REAL NOT NULL,
    d3 REAL NOT NULL,
    rvdsa_sr REAL NOT NULL,
    voxel_coverage REAL NOT NULL,
    left_rvdsa_sr REAL NOT NULL,
    right_rvdsa_sr REAL NOT NULL,
    left_voxel REAL NOT NULL,
    right_voxel REAL NOT NULL,
    speculative BOOLEAN NOT NULL,
    worker TEXT NOT NULL,
    elapsed_s REAL NOT NULL,
    result TEXT NOT NULL,
    created_ms INTEGER NOT NULL,
    UNIQUE (run_id, iteration, design_key, anatomy_hash)
);

CREATE INDEX evaluations_run ON evaluations (run_id, iteration);

CREATE TABLE iterations (
    run_id INTEGER NOT NULL REFERENCES runs (id),
    iteration INTEGER NOT NULL,
    c1 REAL NOT NULL,
    c2 REAL NOT NULL,
    c3 REAL NOT NULL,
    objective REAL NOT NULL,
    accepted BOOLEAN NOT NULL,
    x1 REAL NOT NULL,
    x2 REAL NOT NULL,
    x3 REAL NOT NULL,
    current_objective REAL NOT NULL,
    b1 REAL NOT NULL,
    b2 REAL NOT NULL,
    b3 REAL NOT NULL,
    best_objective REAL NOT NULL,
    budget INTEGER NOT NULL,
    temperature REAL NOT NULL,
    acceptance_temperature REAL NOT NULL,
    state TEXT NOT NULL,
    created_ms INTEGER NOT NULL,
    PRIMARY KEY (run_id, iteration)
);
