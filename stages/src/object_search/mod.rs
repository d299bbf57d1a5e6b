//! Stage kind `object_search` (per-scene): the object-search paper's affordance-driven active
//! search — where a mobile robot should stand and look to find computer monitors — planned from
//! a room's affordance map, and evaluated in simulation on rooms whose monitors are known.
//!
//! 1. Affordance likelihood P(A_k | X_k, λ) per pose: `calibrated` (default: the model's Platt
//!    calibration, fitted on its validation scores), `exp` (for the Gaussian model, whose score
//!    is the log of eq. 7: P ∝ exp(score − max)) or `sigmoid` (1 / (1 + exp(−(score −
//!    threshold) / temperature)), centred on the model's threshold). Only the `top_fraction`
//!    most likely poses contribute, and of those only poses with P ≥ `min_likelihood`.
//! 2. The robot–human relationship R_s ~ N(μ_s, Σ_s) in the skeleton's frame (eq. 8), from
//!    `robot` (or fitted to `robot_examples`), mapped to the world per skeleton with the
//!    rotation B (eqs. 9–10).
//! 3. The viewpoint likelihood P(z | Y_j) ∝ Σ_k P(A_k) · N(Y_j; η_k) (eq. 11) at every free cell
//!    (the robot's footprint of radius `robot_radius_m` clear of obstacles between 5 cm and
//!    1.8 m, from a 2-D exact distance transform) × `headings` headings.
//! 4. Viewpoints: local maxima with non-maximum suppression (`nms_radius_m`), up to `budget`;
//!    ordered by the nearest-neighbour TSP heuristic over shortest collision-free 8-connected
//!    grid paths from `start_m` (default: the room centre). Candidates are restricted to the
//!    largest connected free region, and the start is its cell nearest to `start_m`.
//! 5. Simulation (when the room's layout is wired, `rooms`): at each viewpoint the camera
//!    (`camera`: height, horizontal and vertical field of view, range) takes one snap; a monitor
//!    is in it when its centre is inside the view and the ray to it (parry3d, against every solid
//!    of the room) first hits the monitor itself. A detector finds each visible monitor with
//!    probability `detector.hit_rate` and reports a false alarm in a snap without one with
//!    `detector.false_alarm_rate` (seeded). The paper's Table I quantities (monitors in the room,
//!    snaps, snaps with a monitor, monitors found, precision, recall) and the path length are
//!    reported for the plan and for a lawn-mower sweep of the free space with the same budget.
//!
//! Output `search/`: `search.json` (both plans, their tours and Table I), `viewpoints.parquet`,
//! and figures `likelihood.svg` (the affordance probability on the 2-D map, the paper's Fig. 4),
//! `plan.svg` (viewpoints with view directions and the tour, Figs. 5–7) and `baseline.svg`.
//!
//! Cache key: its params (affordance, budget, camera, detector, likelihood, robot), the scene's map
//! and grid, and the generated rooms' ground truth when wired (the engine adds the cache format,
//! the kind, its `VERSION` and, per scene, the scene id; timings, warnings and `[resources]` never
//! enter it).

pub mod plan;
pub mod stage;

pub use stage::*;
