//! The [`Storage`](super::Storage) implementation, written once for both SQL databases; each
//! database supplies its pool type and placeholder style. Every statement is a constant of
//! `rows.rs` (placeholders rewritten), never text built from input: `AssertSqlSafe` holds.

/// Implements `Storage` for `$store { pool: $pool }`; `$sql` maps `?`-style SQL to the
/// database's placeholders.
macro_rules! impl_sql_storage {
    ($store:ty, $sql:expr) => {
        impl $crate::storage::Storage for $store {
            async fn get_or_create_run(
                &self,
                name: &str,
                settings: &str,
            ) -> $crate::error::Result<$crate::storage::RunRecord> {
                let now = $crate::storage::now_ms();
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::INSERT_RUN)))
                    .bind(name)
                    .bind(settings)
                    .bind(now)
                    .bind(now)
                    .execute(&self.pool)
                    .await?;
                let r = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_RUN)))
                    .bind(name)
                    .fetch_one(&self.pool)
                    .await?;
                rows::run(&r)
            }

            async fn get_run(
                &self,
                name: &str,
            ) -> $crate::error::Result<Option<$crate::storage::RunRecord>> {
                let r = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_RUN)))
                    .bind(name)
                    .fetch_optional(&self.pool)
                    .await?;
                r.as_ref().map(rows::run).transpose()
            }

            async fn list_runs(&self) -> $crate::error::Result<Vec<$crate::storage::RunRecord>> {
                let rs = sqlx::query(sqlx::AssertSqlSafe($sql(rows::LIST_RUNS)))
                    .fetch_all(&self.pool)
                    .await?;
                rs.iter().map(rows::run).collect()
            }

            async fn set_run_status(
                &self,
                run_id: i64,
                status: &str,
                error: Option<&str>,
            ) -> $crate::error::Result<()> {
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::SET_RUN_STATUS)))
                    .bind(status)
                    .bind(error)
                    .bind($crate::storage::now_ms())
                    .bind(run_id)
                    .execute(&self.pool)
                    .await?;
                Ok(())
            }

            async fn set_run_settings(
                &self,
                run_id: i64,
                settings: &str,
            ) -> $crate::error::Result<()> {
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::SET_RUN_SETTINGS)))
                    .bind(settings)
                    .bind($crate::storage::now_ms())
                    .bind(run_id)
                    .execute(&self.pool)
                    .await?;
                Ok(())
            }

            async fn set_serving_heartbeat(
                &self,
                run_id: i64,
                heartbeat_ms: u64,
            ) -> $crate::error::Result<()> {
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::SET_SERVING_HEARTBEAT)))
                    .bind(heartbeat_ms as i64)
                    .bind($crate::storage::now_ms())
                    .bind(run_id)
                    .execute(&self.pool)
                    .await?;
                Ok(())
            }

            async fn put_anatomy(
                &self,
                hash: &str,
                name: &str,
                blob: &[u8],
            ) -> $crate::error::Result<()> {
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::INSERT_ANATOMY)))
                    .bind(hash)
                    .bind(name)
                    .bind(blob)
                    .bind($crate::storage::now_ms())
                    .execute(&self.pool)
                    .await?;
                Ok(())
            }

            async fn get_anatomy(&self, hash: &str) -> $crate::error::Result<Option<Vec<u8>>> {
                let r = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_ANATOMY)))
                    .bind(hash)
                    .fetch_optional(&self.pool)
                    .await?;
                Ok(match r {
                    Some(r) => Some(sqlx::Row::try_get::<Vec<u8>, _>(&r, "blob")?),
                    None => None,
                })
            }

            async fn insert_evaluation(
                &self,
                e: &$crate::storage::EvaluationRecord,
            ) -> $crate::error::Result<$crate::storage::Inserted> {
                let key = $crate::storage::EvaluationRecord::design_key(&e.design);
                let done = sqlx::query(sqlx::AssertSqlSafe($sql(rows::INSERT_EVALUATION)))
                    .bind(e.run_id)
                    .bind(e.iteration as i64)
                    .bind(e.candidate as i64)
                    .bind(&key)
                    .bind(&e.anatomy_hash)
                    .bind(e.budget as i64)
                    .bind(e.seed as i64)
                    .bind(e.design[0])
                    .bind(e.design[1])
                    .bind(e.design[2])
                    .bind(e.rvdsa_sr)
                    .bind(e.voxel_coverage)
                    .bind(e.left_rvdsa_sr)
                    .bind(e.right_rvdsa_sr)
                    .bind(e.left_voxel)
                    .bind(e.right_voxel)
                    .bind(e.speculative)
                    .bind(e.run_id)
                    .bind(e.iteration as i64)
                    .bind(e.design[0])
                    .bind(e.design[1])
                    .bind(e.design[2])
                    .bind(&e.worker)
                    .bind(e.elapsed_s)
                    .bind(&e.result)
                    .bind(e.created_ms)
                    .execute(&self.pool)
                    .await?;
                if done.rows_affected() == 1 {
                    return Ok($crate::storage::Inserted::New);
                }
                let r = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_EVALUATION)))
                    .bind(e.run_id)
                    .bind(e.iteration as i64)
                    .bind(&key)
                    .bind(&e.anatomy_hash)
                    .fetch_one(&self.pool)
                    .await?;
                Ok($crate::storage::Inserted::Existing(Box::new(
                    rows::evaluation(&r)?,
                )))
            }

            async fn evaluations(
                &self,
                run_id: i64,
            ) -> $crate::error::Result<Vec<$crate::storage::EvaluationRecord>> {
                let rs = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_EVALUATIONS)))
                    .bind(run_id)
                    .fetch_all(&self.pool)
                    .await?;
                rs.iter().map(rows::evaluation).collect()
            }

            async fn evaluations_with_results(
                &self,
                run_id: i64,
            ) -> $crate::error::Result<Vec<$crate::storage::EvaluationRecord>> {
                let rs = sqlx::query(sqlx::AssertSqlSafe($sql(
                    rows::SELECT_EVALUATIONS_WITH_RESULTS,
                )))
                .bind(run_id)
                .fetch_all(&self.pool)
                .await?;
                rs.iter().map(rows::evaluation).collect()
            }

            async fn insert_iteration(
                &self,
                it: &$crate::storage::IterationRecord,
            ) -> $crate::error::Result<()> {
                let mut tx = self.pool.begin().await?;
                let done = sqlx::query(sqlx::AssertSqlSafe($sql(rows::INSERT_ITERATION)))
                    .bind(it.run_id)
                    .bind(it.iteration as i64)
                    .bind(it.candidate[0])
                    .bind(it.candidate[1])
                    .bind(it.candidate[2])
                    .bind(it.objective)
                    .bind(it.accepted)
                    .bind(it.current[0])
                    .bind(it.current[1])
                    .bind(it.current[2])
                    .bind(it.current_objective)
                    .bind(it.best[0])
                    .bind(it.best[1])
                    .bind(it.best[2])
                    .bind(it.best_objective)
                    .bind(it.budget as i64)
                    .bind(it.temperature)
                    .bind(it.acceptance_temperature)
                    .bind(&it.state)
                    .bind(it.created_ms)
                    .execute(&mut *tx)
                    .await?;
                if done.rows_affected() == 0 {
                    let r = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_ITERATION)))
                        .bind(it.run_id)
                        .bind(it.iteration as i64)
                        .fetch_one(&mut *tx)
                        .await?;
                    if !rows::iteration(&r)?.same_decision(it) {
                        return Err($crate::error::CoordinatorError::IterationConflict {
                            run_id: it.run_id,
                            iteration: it.iteration,
                        });
                    }
                }
                sqlx::query(sqlx::AssertSqlSafe($sql(rows::MARK_SPECULATIVE)))
                    .bind(true)
                    .bind(it.run_id)
                    .bind(it.iteration as i64)
                    .bind($crate::storage::EvaluationRecord::design_key(&it.candidate))
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await?;
                Ok(())
            }

            async fn iterations(
                &self,
                run_id: i64,
            ) -> $crate::error::Result<Vec<$crate::storage::IterationRecord>> {
                let rs = sqlx::query(sqlx::AssertSqlSafe($sql(rows::SELECT_ITERATIONS)))
                    .bind(run_id)
                    .fetch_all(&self.pool)
                    .await?;
                rs.iter().map(rows::iteration).collect()
            }

            async fn lock_run(
                &self,
                run_id: i64,
            ) -> $crate::error::Result<Option<$crate::storage::RunLock>> {
                // Each database locks its own way (`lock.rs`).
                self.take_run_lock(run_id).await
            }
        }
    };
}

pub(crate) use impl_sql_storage;
