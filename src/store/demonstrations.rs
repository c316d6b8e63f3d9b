//! Demonstrations repository.

use crate::store::sql::{query, query_scalar, Row};

use crate::api::{Demonstration, Image};
use crate::store::{from_json, from_json_opt, to_json, Connection, StoreResult, Timestamp};

/// A validated, encoded demonstration ready to insert.
#[derive(Debug, Clone)]
pub struct NewDemonstrationRecord {
    /// Context (length C).
    pub context: Vec<f64>,
    /// Encoded parameters (length D).
    pub weights: Vec<f64>,
    /// The uploaded trajectory, if it came as one.
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// DMP start position taken from the trajectory.
    pub start: Option<Vec<f64>>,
    /// DMP goal position taken from the trajectory.
    pub goal: Option<Vec<f64>>,
    /// Reward, if given.
    pub reward: Option<f64>,
    /// Label, if given.
    pub label: Option<String>,
    /// The demonstration of another task this one pairs with, if any.
    pub source_demonstration: Option<i64>,
    /// Image, if given (checked by the service).
    pub image: Option<Image>,
}

/// Inserts one demonstration of `task_id` and returns its id.
pub async fn insert(
    conn: &mut Connection,
    task_id: i64,
    demo: &NewDemonstrationRecord,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO demonstrations (task_id, context_json, weights_json, trajectory_json,
                                     start_json, goal_json, reward, label,
                                     source_demonstration_id, image_json, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11) RETURNING id",
    )
    .bind(task_id)
    .bind(to_json(&demo.context))
    .bind(to_json(&demo.weights))
    .bind(demo.trajectory.as_ref().map(to_json))
    .bind(demo.start.as_ref().map(to_json))
    .bind(demo.goal.as_ref().map(to_json))
    .bind(demo.reward)
    .bind(&demo.label)
    .bind(demo.source_demonstration)
    .bind(demo.image.as_ref().map(to_json))
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

fn demonstration_from_row(row: &Row) -> StoreResult<Demonstration> {
    Ok(Demonstration {
        id: row.try_get("id")?,
        task_id: row.try_get("task_id")?,
        context: from_json("demonstrations.context_json", row.try_get("context_json")?)?,
        weights: from_json("demonstrations.weights_json", row.try_get("weights_json")?)?,
        trajectory: from_json_opt(
            "demonstrations.trajectory_json",
            row.try_get("trajectory_json")?,
        )?,
        reward: row.try_get("reward")?,
        label: row.try_get("label")?,
        source_demonstration: row.try_get("source_demonstration_id")?,
        image: from_json_opt("demonstrations.image_json", row.try_get("image_json")?)?,
        created_at: row.try_get("created_at")?,
    })
}

/// Up to `limit` demonstrations of a task with ids greater than `after`, with
/// their images only when `with_images` (an image may be 49,152 numbers).
pub async fn list(
    conn: &mut Connection,
    task_id: i64,
    after: i64,
    limit: i64,
    with_images: bool,
) -> StoreResult<Vec<Demonstration>> {
    let rows = query(
        "SELECT id, task_id, context_json, weights_json, trajectory_json, reward, label,
                source_demonstration_id, CASE WHEN $1 = 1 THEN image_json END AS image_json,
                created_at
         FROM demonstrations WHERE task_id = $2 AND id > $3 ORDER BY id LIMIT $4",
    )
    .bind(with_images)
    .bind(task_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(demonstration_from_row).collect()
}

/// The task of each of `ids` that exists, as (id, task id).
pub async fn tasks_of(conn: &mut Connection, ids: &[i64]) -> StoreResult<Vec<(i64, i64)>> {
    let mut found = Vec::with_capacity(ids.len());
    for &id in ids {
        let task: Option<i64> = query_scalar("SELECT task_id FROM demonstrations WHERE id = $1")
            .bind(id)
            .fetch_optional(&mut *conn)
            .await?;
        found.extend(task.map(|t| (id, t)));
    }
    Ok(found)
}

/// (id, weights of its source demonstration of `source_task_id`) of every
/// demonstration of `task_id` with an id up to `through`, in id order; `None`
/// for a demonstration without a source in that task.
pub async fn source_weights(
    conn: &mut Connection,
    task_id: i64,
    source_task_id: i64,
    through: i64,
) -> StoreResult<Vec<(i64, Option<(i64, Vec<f64>)>)>> {
    let rows = query(
        "SELECT d.id, s.id AS source_id, s.weights_json FROM demonstrations d
         LEFT JOIN demonstrations s ON s.id = d.source_demonstration_id AND s.task_id = $1
         WHERE d.task_id = $2 AND d.id <= $3 ORDER BY d.id",
    )
    .bind(source_task_id)
    .bind(task_id)
    .bind(through)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            let source: Option<i64> = row.try_get("source_id")?;
            let weights = match source {
                Some(id) => Some((
                    id,
                    from_json("demonstrations.weights_json", row.try_get("weights_json")?)?,
                )),
                None => None,
            };
            Ok((row.try_get("id")?, weights))
        })
        .collect()
}

/// Id and image of every demonstration of a task that carries an image, in id order.
pub async fn images(conn: &mut Connection, task_id: i64) -> StoreResult<Vec<(i64, Image)>> {
    let rows = query(
        "SELECT id, image_json FROM demonstrations
         WHERE task_id = $1 AND image_json IS NOT NULL ORDER BY id",
    )
    .bind(task_id)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok((
                row.try_get("id")?,
                from_json("demonstrations.image_json", row.try_get("image_json")?)?,
            ))
        })
        .collect()
}

/// The largest id of a task's demonstrations (0 when it has none): with
/// [`all_points`] and the other bounded reads it fixes the task's demonstration
/// set as of now.
pub async fn last_id(conn: &mut Connection, task_id: i64) -> StoreResult<i64> {
    query_scalar("SELECT COALESCE(MAX(id), 0) FROM demonstrations WHERE task_id = $1")
        .bind(task_id)
        .fetch_one(conn)
        .await
}

/// Id, context and weights of every demonstration of a task with an id up to
/// `through` (`i64::MAX`: all of them), in id order. Demonstrations are only
/// ever added, with growing ids, so the bound fixes a set as of a moment.
pub async fn all_points(
    conn: &mut Connection,
    task_id: i64,
    through: i64,
) -> StoreResult<Vec<(i64, Vec<f64>, Vec<f64>)>> {
    let rows = query(
        "SELECT id, context_json, weights_json FROM demonstrations
         WHERE task_id = $1 AND id <= $2 ORDER BY id",
    )
    .bind(task_id)
    .bind(through)
    .fetch_all(conn)
    .await?;
    rows.iter().map(point_from_row).collect()
}

/// Id, context, weights and reward of every demonstration of a task that carries
/// a reward, in id order.
pub async fn rewarded_points(
    conn: &mut Connection,
    task_id: i64,
) -> StoreResult<Vec<(i64, Vec<f64>, Vec<f64>, f64)>> {
    let rows = query(
        "SELECT id, context_json, weights_json, reward FROM demonstrations
         WHERE task_id = $1 AND reward IS NOT NULL ORDER BY id",
    )
    .bind(task_id)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            let (id, context, weights) = point_from_row(row)?;
            Ok((id, context, weights, row.try_get("reward")?))
        })
        .collect()
}

/// (id, context, weights) of a demonstration row.
fn point_from_row(row: &Row) -> StoreResult<(i64, Vec<f64>, Vec<f64>)> {
    Ok((
        row.try_get("id")?,
        from_json("demonstrations.context_json", row.try_get("context_json")?)?,
        from_json("demonstrations.weights_json", row.try_get("weights_json")?)?,
    ))
}

/// Mean DMP start and goal over a task's demonstrations with an id up to
/// `through` (`i64::MAX`: all of them) that carry them.
pub async fn mean_start_goal(
    conn: &mut Connection,
    task_id: i64,
    through: i64,
) -> StoreResult<Option<(Vec<f64>, Vec<f64>)>> {
    let rows = query(
        "SELECT start_json, goal_json FROM demonstrations
         WHERE task_id = $1 AND id <= $2 AND start_json IS NOT NULL AND goal_json IS NOT NULL",
    )
    .bind(task_id)
    .bind(through)
    .fetch_all(&mut *conn)
    .await?;
    let mut sums: Option<(Vec<f64>, Vec<f64>)> = None;
    for row in &rows {
        let start: Vec<f64> = from_json("demonstrations.start_json", row.try_get("start_json")?)?;
        let goal: Vec<f64> = from_json("demonstrations.goal_json", row.try_get("goal_json")?)?;
        match sums.as_mut() {
            None => sums = Some((start, goal)),
            Some((s, g)) => {
                s.iter_mut().zip(&start).for_each(|(a, b)| *a += b);
                g.iter_mut().zip(&goal).for_each(|(a, b)| *a += b);
            }
        }
    }
    let n = rows.len() as f64;
    Ok(sums.map(|(s, g)| {
        (
            s.into_iter().map(|v| v / n).collect(),
            g.into_iter().map(|v| v / n).collect(),
        )
    }))
}
