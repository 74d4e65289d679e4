//! `REPORT.md`: the tables beside the published numbers, the figures and the discussion.

use std::collections::BTreeMap;

use super::attribution::{IG_STEPS, IG_STRIDES_PER_TRIAL};
use super::realtime::RtCheck;
use super::results::{Fit, Results, SideBySide};

/// A published number for the side-by-side tables.
struct Published {
    beta: &'static str,
    ci: &'static str,
    df: &'static str,
    p: &'static str,
}

const fn published(
    beta: &'static str,
    ci: &'static str,
    df: &'static str,
    p: &'static str,
) -> Published {
    Published { beta, ci, df, p }
}

const NONE: Published = published("—", "—", "—", "—");

fn fit_cells(f: Option<&Fit>, digits: usize) -> String {
    match f {
        Some(f) => format!(
            "{:.d$} | [{:.d$}, {:.d$}] | {:.1} | {} | {}",
            f.beta,
            f.ci[0],
            f.ci[1],
            f.df,
            p_text(f.p),
            f.n_subjects,
            d = digits
        ),
        None => "— | — | — | — | —".to_string(),
    }
}

fn p_text(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".to_string()
    } else {
        format!("{p:.3}")
    }
}

/// Whether our fit agrees with the paper's finding: same sign, and significant exactly when the
/// paper's is.
fn agreement(ours: Option<&Fit>, paper_positive: bool, paper_significant: bool) -> &'static str {
    match ours {
        None => "not fitted",
        Some(f) => {
            let sign = (f.beta > 0.0) == paper_positive;
            let sig = (f.p < 0.05) == paper_significant;
            match (sign, sig) {
                (true, true) => "agrees",
                (true, false) if paper_significant => "same direction, not significant here",
                (true, false) => "same direction, significant here but not in the paper",
                (false, _) => "opposite direction",
            }
        }
    }
}

fn side_table(
    title: &str,
    unit: &str,
    r: &SideBySide,
    digits: usize,
    paper: [&Published; 3],
    paper_positive: bool,
    paper_significant: [bool; 3],
) -> String {
    let mut s = format!(
        "**{title}** ({unit})\n\n| data | estimate | 95 % CI | df | p | subjects | paper: estimate | 95 % CI | df | p | sign and p < 0.05 as the paper? |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for (i, (label, f)) in [
        ("training", r.training.as_ref()),
        ("deployed", r.deployed.as_ref()),
        ("deployed, AB02 excluded", r.deployed_excl_atypical.as_ref()),
    ]
    .into_iter()
    .enumerate()
    {
        let p = paper[i];
        s += &format!(
            "| {label} | {} | {} | {} | {} | {} | {} |\n",
            fit_cells(f, digits),
            p.beta,
            p.ci,
            p.df,
            p.p,
            if p.beta == "—" {
                "(no published number)"
            } else {
                agreement(f, paper_positive, paper_significant[i])
            }
        );
    }
    let formulas: Vec<String> = [&r.training, &r.deployed, &r.deployed_excl_atypical]
        .iter()
        .filter_map(|f| f.as_ref().map(|f| f.formula.clone()))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    if !formulas.is_empty() {
        s += &format!("\nModels fitted: `{}`.", formulas.join("`, `"));
    }
    for n in &r.notes {
        s += &format!(" {n}.");
    }
    s + "\n\n"
}

/// What the report needs besides `results.json`.
pub struct ReportInputs<'a> {
    /// The command line that made the report.
    pub command: String,
    /// The results.
    pub results: &'a Results,
    /// Wall time of the whole command, s.
    pub wall_s: f64,
    /// Simulated seconds (deployed, training).
    pub simulated_s: (f64, f64),
    /// The real-time check, if it ran.
    pub rt_check: Option<RtCheck>,
}

/// `REPORT.md`.
pub fn markdown(inp: &ReportInputs<'_>) -> String {
    let r = inp.results;
    let mut s = String::new();
    s += "# The paper's evaluation on our closed loop\n\n";
    s += &format!(
        "Made by `{}` in {:.0} s ({:.0} s simulated with the TCN policy, {:.0} s with the \
         demonstrator). Every number here comes from `results.json` next to this file.\n\n",
        inp.command, inp.wall_s, inp.simulated_s.0, inp.simulated_s.1
    );
    s += "## Protocol\n\n";
    s += "Shim et al.'s deployment protocol in the simulator (`osl_sim::protocol`), in-process \
          (the leg's control cycle, osl-cycle, on the simulated leg: sensor check, frozen-command \
          detector and command gate; osl-policy's TCN policy and law; no transport, every command \
          on time):\n\n";
    s += "* **Participants** (none in the training population): AB01–AB03 are able-bodied on a \
          bypass adapter, modelled as loading parameters past the ends of the training \
          population's ranges (12 % more prosthetic-side load than its heaviest loader, 3 % \
          longer stance, a stronger hip, more weight on the prosthesis when standing); AB02 \
          also offloads the prosthesis by 150 % per m/s of speed (the paper's atypical \
          loading); TF01 is a fresh draw of the transfemoral population (65.7 kg, 1.65 m).\n";
    s += "* **Conditions**: level walking 0.4–0.8 m/s in 0.1 steps, 60 s each; ramps 7.8, 9.2, \
          10.8, 12.4° up and down at 0.4 m/s, 30 s each; three stair circuits (12.7 cm rise: \
          level → ascent with the intact side leading → turn in place → descent with the \
          prosthetic side leading → level) and three of the reverse leading limbs.\n";
    s += "* **Training data**: the 18 demonstration subjects of the shipped models' dataset \
          under the impedance demonstrator (the policy that made the dataset, with each \
          subject's own tables where the dataset had them: `--subject-tables`) walking the \
          same conditions, stairs only with the training data's leading limbs.\n";
    s += "* **Stride metrics** (completed strides without a fall; the first two strides of a \
          trial left out): peak stance plantarflexion torque the actuator applied; knee stance \
          pre-flexion = peak knee flexion in the first 30 % of stance; peak stance knee \
          extension (resistive) torque; peak |M_y| in stance; all per kg of body mass.\n\n";
    s += "| cohort | strides LW | RA | RD | SA | SD | falls LW | RA | RD | SA | SD |\n|---|---|---|---|---|---|---|---|---|---|---|\n";
    for cohort in ["training", "deployed"] {
        let st = &r.strides[cohort];
        let fa = &r.falls[cohort];
        let m = ["LW", "RA", "RD", "SA", "SD"];
        s += &format!(
            "| {cohort} | {} | {} |\n",
            m.map(|k| st.get(k).copied().unwrap_or(0).to_string())
                .join(" | "),
            m.map(|k| fa.get(k).copied().unwrap_or(0).to_string())
                .join(" | ")
        );
    }
    s += "\n## Gait scorecard\n\n";
    s += "The simulated user's judgement of every stride of every trial (docs/judge.md): the \
          deployed participants under the TCN policy next to the training subjects under the \
          demonstrator. A mode passes with no fall in any stride and at least 90 % of its steady \
          strides walking well; transition strides are in the all-strides column but do not \
          decide. Unlike the stride metrics above, every stride counts here (the first two of a \
          trial too).\n\n";
    let cards: Vec<(&str, &serde_json::Value)> = ["deployed", "training"]
        .iter()
        .filter_map(|c| r.scorecard.get(*c).map(|v| (*c, v)))
        .collect();
    crate::compare::scorecard_table(&mut s, "cohort", &cards);
    s += "\n## Level walking: peak ankle torque scales with speed\n\n";
    s += &side_table(
        "peak ankle torque ~ speed + (speed | subject)",
        "Nm/kg per m/s",
        &r.lw_speed_slope,
        2,
        [
            &published("0.96", "[0.42, 1.50]", "15.0", "0.002"),
            &published("0.52", "[−0.29, 1.33]", "3.0", "0.076"),
            &published("0.85", "[0.63, 1.07]", "3.1", "0.001"),
        ],
        true,
        [true, false, true],
    );
    s += "![peak ankle torque vs speed](ankle_speed.png)\n\n";
    s += "## Why: integrated gradients and the M_y ablation\n\n";
    match &r.ig {
        Some(ig) => {
            s += &format!(
                "{} windows (the predicted peak plantarflexion of {IG_STRIDES_PER_TRIAL} strides \
                 in each of the deployed LW trials; 187 samples each), baseline = the \
                 cross-participant mean of quiet standing, {IG_STEPS}-step midpoint Riemann sum \
                 on the burn network rebuilt from `models/stance.onnx` (its output equals \
                 tract's in-loop prediction within {:.1e} Nm/kg). Completeness error: mean \
                 {:.3} %, max {:.3} % (goal < 1 %). {:.2} s per window.\n\n",
                ig.windows,
                ig.burn_vs_tract_max_abs,
                ig.completeness_error_mean * 100.0,
                ig.completeness_error * 100.0,
                ig.seconds_per_window
            );
            s += &format!(
                "Predicted peak plantarflexion rose by **{:.3} Nm/kg** above the baseline \
                 (paper: 0.714). M_y's share: **{:.0} %** (paper: ~72 %, mean signed IG 0.51 \
                 Nm/kg; ankle angle next with 0.26).\n\n| rank | channel | mean signed IG (Nm/kg) |\n|---|---|---|\n",
                ig.mean_rise_nm_per_kg,
                ig.my_share * 100.0
            );
            for (i, c) in ig.top10.iter().enumerate() {
                s += &format!("| {} | `{}` | {:.3} |\n", i + 1, c.channel, c.ig);
            }
            s += &format!(
                "\nThe out-of-plane channels (acc y, gyro x and z of the three IMUs; Fy, Mx, Mz \
                 of the load cell; a sagittal gait does not drive them) carry **{:.0} %** of the \
                 attribution (sum of mean |signed IG|), {} of them in the top ten.\n",
                ig.out_of_plane_share * 100.0,
                ig.out_of_plane_in_top10
            );
            s += "\n![IG top 10](ig_top10.png)\n\n";
        }
        None => s += "Integrated gradients did not run.\n\n",
    }
    if let Some(d) = r.my_zeroing_drop {
        s += &format!(
            "Zeroing M_y (0 Nm) in an offline replay of the deployed LW frames through the \
             stance model lowers the mean predicted peak plantarflexion torque by **{:.0} %** \
             (paper: 76 %). The replay with M_y intact reproduces the loop's predictions bit \
             for bit: {}.\n\n![M_y vs speed](my_speed.png)\n![real vs M_y zeroed](my_zeroed.png)\n\n",
            d * 100.0,
            if r.my_replay_bit_identical {
                "yes"
            } else {
                "**no**"
            }
        );
    }
    s += "## Ramps\n\n";
    s += &side_table(
        "pre-flexion, RA − LW (0.4 m/s): outcome ~ mode + (mode | subject)",
        "deg",
        &r.ra_minus_lw_preflex,
        2,
        [
            &NONE,
            &published("5.03", "[1.25, 8.81]", "5.0", "0.019"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += &side_table(
        "pre-flexion ~ grade + (grade | subject), RA",
        "deg per deg",
        &r.ra_grade_slope,
        2,
        [
            &published("3.30", "[1.83, 4.77]", "7.5", "< 0.001"),
            &published("2.92", "[0.53, 5.30]", "4.0", "0.027"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += "![RA pre-flexion vs grade](ra_preflexion.png)\n\n";
    s += &side_table(
        "peak resistive knee torque ~ grade + (grade | subject), RD",
        "Nm/kg per deg",
        &r.rd_grade_slope,
        3,
        [&published("0.014", "—", "9.8", "0.097"), &NONE, &NONE],
        true,
        [false, false, false],
    );
    s += &side_table(
        "peak resistive knee torque, RD − LW (0.4 m/s): outcome ~ mode + (mode | subject)",
        "Nm/kg",
        &r.rd_minus_lw_knee,
        3,
        [
            &published("0.164", "[0.051, 0.277]", "12.7", "0.008"),
            &published("0.162", "[0.137, 0.187]", "4.3", "< 0.001"),
            &NONE,
        ],
        true,
        [true, true, true],
    );
    s += "![LW vs RD knee torque (subject means ± 1.96 SE)](rd_lw_knee.png)\n\n";
    s += "## Stair transitions, both leading limbs\n\n";
    s += "TF01's mean stair strides (angles over the whole stride, torques as applied) in the \
          circuit the training data has (intact side leads the ascent, prosthetic side the \
          descent) and in the reverse one the training data never shows, against the training \
          subjects' mean stair strides (grey).\n\n![stairs](stairs.png)\n\n";
    s += &discussion(r);
    if let Some(c) = &inp.rt_check {
        let fmt = |m: &BTreeMap<String, u64>| {
            m.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        s += &format!(
            "## Real time vs in-process\n\n{} walking `{}` as a real-time multi-process run \
             (`osl-supervisor`, iceoryx2, 100 Hz): strides {} (in-process: {}), falls {} \
             (in-process {}), deadline misses {}, safe entries {}.\n\n",
            c.participant,
            c.condition,
            fmt(&c.realtime_strides),
            fmt(&c.offline_strides),
            c.falls[1],
            c.falls[0],
            c.deadline_misses,
            c.safe_entries
        );
    }
    s
}

fn ci_within(inner: &Fit, outer: &Fit) -> bool {
    inner.ci[0] >= outer.ci[0] && inner.ci[1] <= outer.ci[1]
}

fn fit_short(f: Option<&Fit>, digits: usize) -> String {
    f.map_or("not fitted".to_string(), |f| {
        format!(
            "{:.d$} [{:.d$}, {:.d$}], p {}",
            f.beta,
            f.ci[0],
            f.ci[1],
            p_text(f.p),
            d = digits
        )
    })
}

/// The two comparisons the evaluation is for, kept apart: the first hypothesis (does the
/// deployed TCN keep the relations of the data it was trained on, ours) and our numbers against
/// the paper's, training and deployed.
pub fn hypothesis_and_paper(r: &Results) -> String {
    use super::relations::{PAPER_DEPLOYED, PAPER_TRAINING, fits, kept};
    let mut s = "### The hypothesis: the deployed TCN against our own training data\n\n\
                 Whether the networks keep the relations of the labels they learned from (the \
                 paper's first hypothesis, tested on our data, not the paper's):\n\n\
                 | relation | training (ours) | deployed (ours) | kept? |\n|---|---|---|---|\n"
        .to_string();
    let pre = &r.ra_minus_lw_preflex;
    let rows: Vec<(String, &SideBySide)> = PAPER_TRAINING
        .iter()
        .zip(fits(r))
        .map(|(p, f)| (format!("{} ({})", p.name, p.unit), f))
        .chain(std::iter::once((
            "RA − LW knee pre-flexion (deg)".to_string(),
            pre,
        )))
        .collect();
    for (name, f) in &rows {
        s += &format!(
            "| {name} | {} | {} | {} |\n",
            fit_short(f.training.as_ref(), 3),
            fit_short(f.deployed.as_ref(), 3),
            kept(f.training.as_ref(), f.deployed.as_ref())
        );
    }
    s += "\n### Against the paper's numbers\n\n\
          | relation | training, ours | training, paper | deployed, ours | deployed, paper |\n\
          |---|---|---|---|---|\n";
    for ((p, f), dep) in PAPER_TRAINING.iter().zip(fits(r)).zip(PAPER_DEPLOYED) {
        s += &format!(
            "| {} ({}) | {} | {}{} | {} | {} |\n",
            p.name,
            p.unit,
            fit_short(f.training.as_ref(), 3),
            p.estimate,
            p.ci.map_or(String::new(), |c| format!(" [{}, {}]", c[0], c[1])),
            fit_short(f.deployed.as_ref(), 3),
            dep.map_or("—".to_string(), |(b, pv)| format!(
                "{b}, p {}",
                p_text(pv)
            ))
        );
    }
    s += &format!(
        "| RA − LW knee pre-flexion (deg) | {} | — | {} | 5.03, p 0.019 |\n",
        fit_short(pre.training.as_ref(), 3),
        fit_short(pre.deployed.as_ref(), 3)
    );
    if let Some(ig) = &r.ig {
        s += &format!(
            "| M_y share of the predicted push-off rise (IG) | — | — | {:.0} % | ≈ 72 % |\n",
            ig.my_share * 100.0
        );
    }
    s += "\n";
    s
}

/// The section saying where our loop reproduces the paper's relations and where not, from the
/// numbers, followed by what the simulation can and cannot show.
pub fn discussion(r: &Results) -> String {
    let mut s = "## Where our loop agrees with the paper, and where it does not\n\n".to_string();
    s += &hypothesis_and_paper(r);
    let lw = &r.lw_speed_slope;
    if let (Some(t), Some(d)) = (lw.training.as_ref(), lw.deployed.as_ref()) {
        s += &format!(
            "* **Speed scaling.** Training {}; deployed {}{}. ",
            fit_short(Some(t), 2),
            fit_short(Some(d), 2),
            lw.deployed_excl_atypical
                .as_ref()
                .map_or(String::new(), |e| format!(
                    "; without AB02 {}",
                    fit_short(Some(e), 2)
                ))
        );
        s += if d.beta > 0.0 && d.p < 0.05 {
            "The deployed controller reproduces a positive, significant speed scaling"
        } else if d.beta > 0.0 {
            "The deployed slope is positive but not significant"
        } else {
            "The deployed slope does **not** reproduce the training scaling"
        };
        if let Some(e) = lw.deployed_excl_atypical.as_ref() {
            s += if ci_within(e, t) {
                "; without AB02 its CI lies inside the training CI, as in the paper. "
            } else {
                "; without AB02 its CI is not inside the training CI (the paper's was). "
            };
            s += if e.beta > d.beta {
                "Excluding AB02 raises the slope, as in the paper: our AB02 offloads the \
                 prosthesis as speed rises, and the network follows the load.\n"
            } else {
                "Excluding AB02 does not raise the slope here, unlike the paper.\n"
            };
        } else {
            s += ".\n";
        }
    }
    if let Some(ig) = &r.ig {
        s += &format!(
            "* **Attribution.** M_y carries {:.0} % of the predicted peak-torque rise (paper ~72 %); \
             the top channel is `{}`. ",
            ig.my_share * 100.0,
            ig.top10.first().map_or("?", |c| c.channel.as_str())
        );
        if let Some(d) = r.my_zeroing_drop {
            s += &format!(
                "Zeroing M_y removes {:.0} % of the predicted peak (paper 76 %){}.\n",
                d * 100.0,
                if (d - ig.my_share).abs() < 0.15 {
                    ", close to the IG share, as in the paper"
                } else {
                    "; here the ablation and the IG share differ by more than 15 points \
                     (zeroing M_y is a large move off the training distribution, so the \
                     network's response to it is not the path integral IG measures)"
                }
            );
        } else {
            s += "\n";
        }
    }
    let dep_falls: u32 = r.falls.get("deployed").map_or(0, |m| m.values().sum());
    let list = |cohort: &str| {
        r.falls_by_condition.get(cohort).map_or(String::new(), |m| {
            m.iter()
                .map(|(k, v)| format!("`{k}` {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        })
    };
    let who = |cohort: &str| {
        r.falls_by_participant
            .get(cohort)
            .map_or(String::new(), |m| {
                m.iter()
                    .map(|(name, conds)| {
                        let n: u32 = conds.values().sum();
                        let c = conds
                            .iter()
                            .map(|(k, v)| format!("`{k}` {v}"))
                            .collect::<Vec<_>>()
                            .join(", ");
                        format!("{name} {n} ({c})")
                    })
                    .collect::<Vec<_>>()
                    .join("; ")
            })
    };
    s += &format!(
        "* **Falls.** The deployed TCN fell {dep_falls} times over the protocol (by condition, \
         all participants: {}; by participant: {}); the paper reports none. The demonstrator \
         fell too ({}; by participant: {}). Falls \
         are simulator events (knee flexion 25° past the user's expectation under load), and \
         strides with a fall are in no statistic, so a condition where nearly every stride \
         falls has no strides to fit: where a table above says *not fitted* for lack of \
         subjects, that is the reason.\n\n",
        list("deployed"),
        who("deployed"),
        list("training"),
        who("training")
    );
    s += "What this can and cannot show. The simulated user's gait (thigh motion, ground \
          reaction, the joint moments that hold the expected posture) is prescribed by templates \
          whose speed, grade and mode relations were set from the paper and the literature \
          (`osl_sim` docs): the *training* column reproducing the paper is a check of the \
          generator, not a finding. The *deployed* column is a real closed-loop result: the \
          joint torques and angles there are what the TCN policy and its law produced on a \
          physical plant, for people the networks never saw. The bypass fitting is a shift of \
          loading parameters, not a model of a bypass adapter's mechanics, and four simulated \
          participants give the same few degrees of freedom as the paper's four people.\n\n";
    s
}
