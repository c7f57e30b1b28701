//! Stage `report`: the whole analysis of a campaign as one self-contained HTML page,
//! with the thesis's figures redrawn from this campaign's artifacts and numbered as in
//! the thesis, its published numbers beside ours, the recovery of the twin's truth,
//! and under every figure and table the artifacts it read, their hashes and the keys
//! of the stages that made them. Each figure is also an SVG file of its own.
//!
//! Nothing on the page varies between runs with the same inputs: no date, no random
//! id. The page shows its own key instead of a date.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::api::{FileDecl, InputDecl, Inputs, Media, OutputDecl, Provenance, Stage, StageError, StageOutput, Table};
use crate::models::rigid::RigidTransform;
use crate::models::track::{self, HorizontalRow, Track, VerticalRow};
use crate::report::html::{escape, num, HtmlTable};
use crate::report::plot::{colour, Chart, Panel, Series, Style};
use crate::table::{bool_column, f64_column, i64_column, optional_f64_column, optional_i64_column, str_column};

pub mod html;
pub mod plot;

pub struct Report;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {
    /// The page's title.
    pub title: String,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            title: "Wheel-rail contact forces on a 1:10 scaled vehicle: the analysis of this campaign".into(),
        }
    }
}

/// The track and wheelset figures (ids on the page and `figure_<id>` files), in page
/// order, each numbered as in the thesis.
pub const TRACK_FIGURES: &[&str] = &[
    "2_29_centre_line",
    "2_29_fit_residuals",
    "2_30_heights",
    "2_32_gauge",
    "2_33_cant_angle",
    "2_34_cross_level",
    "2_36_alignment",
    "2_37_vertical_profile",
    "2_38_rails_lateral",
    "2_39_rails_vertical",
];
pub const WHEELSET_FIGURES: &[&str] = &[
    "3_23_fem_vs_bench",
    "3_24_vertical_load",
    "3_28_contact_point_gauges",
    "4_6_springs_right",
    "4_7_springs_left",
    "4_8_laser_deflection",
    "4_9_contact_point_lasers",
    "4_17_roughness_correction",
];
/// The figures of one experiment with a log: `<id>_<suffix>`.
pub const RUN_FIGURES: &[&str] = &[
    "velocity",
    "imu_box",
    "imu_frame",
    "normal_force",
    "lateral_force",
    "lateral_force_apart",
];

const IMU_QUANTITIES: [(&str, &str); 6] = [
    ("ax_m_s2", "a_x (m/s²)"),
    ("ay_m_s2", "a_y (m/s²)"),
    ("az_m_s2", "a_z (m/s²)"),
    ("wx_rad_s", "ω_x (rad/s)"),
    ("wy_rad_s", "ω_y (rad/s)"),
    ("wz_rad_s", "ω_z (rad/s)"),
];

const PANEL_PX: u32 = 250;
const SMALL_PANEL_PX: u32 = 150;

impl Stage for Report {
    const KIND: &'static str = "report";
    const DOC: &'static str = "the thesis analysis of this campaign as one HTML page, each figure traced to its artifacts";
    const MODULE: &'static str = "report.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "centre_line",
            many: false,
            optional: false,
            doc: "station_sync.centre_line",
        },
        InputDecl {
            slot: "horizontal",
            many: false,
            optional: false,
            doc: "geometry_fit.horizontal",
        },
        InputDecl {
            slot: "vertical",
            many: false,
            optional: false,
            doc: "geometry_fit.vertical",
        },
        InputDecl {
            slot: "placement",
            many: false,
            optional: false,
            doc: "geometry_fit.placement",
        },
        InputDecl {
            slot: "residuals",
            many: false,
            optional: false,
            doc: "geometry_fit.residuals",
        },
        InputDecl {
            slot: "fit_stats",
            many: false,
            optional: false,
            doc: "geometry_fit.fit_stats",
        },
        InputDecl {
            slot: "at_points",
            many: false,
            optional: false,
            doc: "irregularities.at_points",
        },
        InputDecl {
            slot: "rails",
            many: false,
            optional: false,
            doc: "irregularities.rails",
        },
        InputDecl {
            slot: "quality",
            many: false,
            optional: false,
            doc: "irregularities.quality",
        },
        InputDecl {
            slot: "peaks",
            many: false,
            optional: false,
            doc: "irregularities.peaks",
        },
        InputDecl {
            slot: "meter",
            many: false,
            optional: false,
            doc: "the gauge and cant meter's record (data/survey/gauge_cant_meter.csv)",
        },
        InputDecl {
            slot: "fem_vs_bench",
            many: false,
            optional: false,
            doc: "bench_calibration.fem_vs_bench",
        },
        InputDecl {
            slot: "vertical_load",
            many: false,
            optional: false,
            doc: "bench_calibration.vertical_load",
        },
        InputDecl {
            slot: "contact_point",
            many: false,
            optional: false,
            doc: "bench_calibration.contact_point",
        },
        InputDecl {
            slot: "laser_deflection",
            many: false,
            optional: false,
            doc: "bench_calibration.laser_deflection",
        },
        InputDecl {
            slot: "spring_points",
            many: false,
            optional: false,
            doc: "bench_calibration.spring_points",
        },
        InputDecl {
            slot: "springs",
            many: false,
            optional: false,
            doc: "bench_calibration.springs",
        },
        InputDecl {
            slot: "bench_summary",
            many: false,
            optional: false,
            doc: "bench_calibration.summary",
        },
        InputDecl {
            slot: "roughness_trace",
            many: false,
            optional: false,
            doc: "roughness.validation_trace",
        },
        InputDecl {
            slot: "roughness_check",
            many: false,
            optional: false,
            doc: "roughness.check",
        },
        InputDecl {
            slot: "run_odometry",
            many: true,
            optional: false,
            doc: "track_run@*.odometry",
        },
        InputDecl {
            slot: "run_imu",
            many: true,
            optional: false,
            doc: "track_run@*.imu",
        },
        InputDecl {
            slot: "run_forces",
            many: true,
            optional: false,
            doc: "track_run@*.forces",
        },
        InputDecl {
            slot: "run_summary",
            many: true,
            optional: false,
            doc: "track_run@*.summary",
        },
        InputDecl {
            slot: "run_sections",
            many: true,
            optional: false,
            doc: "track_run@*.sections",
        },
        InputDecl {
            slot: "sim_forces",
            many: true,
            optional: false,
            doc: "simulation@*.forces",
        },
        InputDecl {
            slot: "sim_motion",
            many: true,
            optional: false,
            doc: "simulation@*.motion",
        },
        InputDecl {
            slot: "sim_summary",
            many: true,
            optional: false,
            doc: "simulation@*.summary",
        },
        InputDecl {
            slot: "sim_3d_forces",
            many: true,
            optional: false,
            doc: "simulation_3d@*.forces (the full 3D model; drawn beside the reduced one where present)",
        },
        InputDecl {
            slot: "sim_3d_motion",
            many: true,
            optional: false,
            doc: "simulation_3d@*.motion",
        },
        InputDecl {
            slot: "sim_band",
            many: true,
            optional: true,
            doc: "simulation@*.ensemble_band (the reduced model's ensemble over the second curve, drawn as its band)",
        },
        InputDecl {
            slot: "sim_3d_band",
            many: true,
            optional: true,
            doc: "simulation_3d@*.ensemble_band (the full 3D model's)",
        },
        InputDecl {
            slot: "table_6_2",
            many: false,
            optional: false,
            doc: "simulation_summary.table_6_2",
        },
        InputDecl {
            slot: "checks",
            many: false,
            optional: false,
            doc: "validation.checks",
        },
        InputDecl {
            slot: "calibration_identified",
            many: false,
            optional: true,
            doc: "calibration.identified (the Calibration section, where the pipeline calibrates)",
        },
        InputDecl {
            slot: "calibration_fit",
            many: false,
            optional: true,
            doc: "calibration.fit",
        },
        InputDecl {
            slot: "calibration_fit_runs",
            many: false,
            optional: true,
            doc: "calibration.fit_runs",
        },
        InputDecl {
            slot: "sim_calibrated_forces",
            many: true,
            optional: true,
            doc: "simulation_calibrated@{id}.forces (the reduced model at its identified params)",
        },
        InputDecl {
            slot: "sim_3d_calibrated_forces",
            many: true,
            optional: true,
            doc: "simulation_3d_calibrated@{id}.forces",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[];
    const FILES: &'static [FileDecl] = &[
        FileDecl {
            name: "page",
            doc: "the report: one HTML page, inline SVG and CSS, no script",
            media: Media::Html,
        },
        FileDecl {
            name: "figure_*",
            doc: "one figure of the report as an SVG file",
            media: Media::Svg,
        },
    ];
    const PROVENANCE: bool = true;
    /// It summarises what succeeded: a failed run leaves its rows out.
    const PARTIAL: bool = true;
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let provenance = inputs.provenance.clone().unwrap_or_default();
        let mut page = Page::new(&provenance);
        // a partial run (a stage upstream failed) says first what it could not show,
        // and draws each section it still can
        unavailable_section(&mut page, inputs);
        let track = page.guarded(inputs, "track", "The track (chapter 2)", |page| track_section(page, inputs))?;
        page.guarded(inputs, "wheelset", "The dynamometric wheelset (chapters 3 and 4)", |page| {
            wheelset_section(page, inputs)
        })?;
        if let Some(track) = &track {
            page.guarded(inputs, "runs", "Runs on the track (chapter 6)", |page| {
                runs_section(page, inputs, track)
            })?;
        }
        page.guarded(inputs, "table-6-2", "Table 6.2", |page| table_6_2_section(page, inputs))?;
        if let Some(track) = &track {
            page.guarded(inputs, "calibration", "The calibration", |page| {
                calibration_section(page, inputs, track)
            })?;
        }
        page.guarded(inputs, "validation", "Validation against the twin's truth", |page| {
            validation_section(page, inputs)
        })?;
        let left_out = page.left_out.clone();
        let (html, mut files) = page.finish(&params.title);
        let mut out = StageOutput::default();
        out.summary
            .push(format!("{} figures, page {:.2} MB", files.len(), html.len() as f64 / 1e6));
        if !inputs.unavailable.is_empty() {
            out.summary.push(format!(
                "partial: without the outputs of {}; sections not shown: {}",
                unavailable_stages(inputs).join(", "),
                if left_out.is_empty() { "none".into() } else { left_out.join(", ") }
            ));
        }
        files.insert("page".into(), html.into_bytes());
        out.files = files;
        Ok(out)
    }
}

/// The page as it is built: sections, a table of contents, and the figures' SVGs.
struct Page<'a> {
    provenance: &'a Provenance,
    body: String,
    toc: Vec<(String, String, u8)>,
    figures: BTreeMap<String, Vec<u8>>,
    /// Sections a partial run could not draw, by title.
    left_out: Vec<String>,
}

/// The stages whose outputs a partial run goes without, each once, in order.
fn unavailable_stages(inputs: &Inputs) -> Vec<String> {
    let mut stages: Vec<String> = Vec::new();
    for u in &inputs.unavailable {
        if !stages.contains(&u.stage) {
            stages.push(u.stage.clone());
        }
    }
    stages
}

/// What a partial run could not show, and why: each stage whose outputs it lacks, with
/// that stage's error (or the upstream failure that kept it from running).
fn unavailable_section(page: &mut Page, inputs: &Inputs) {
    if inputs.unavailable.is_empty() {
        return;
    }
    page.section(
        "unavailable",
        "What this run could not show",
        "Some stages failed in the run that drew this page. It shows what succeeded; the figures, tables and columns that need the outputs below are left out or empty. The run exited with an error, and this page is not in <code>pipeline.lock</code>: fix the cause and run again.",
    );
    let mut t = HtmlTable::new(
        "table-unavailable",
        "The stages whose outputs this page goes without.",
        &["stage", "why", "inputs of the report it leaves out"],
    );
    // the stages that failed first, then those not run for them
    let mut stages = unavailable_stages(inputs);
    stages.sort_by_key(|stage| {
        inputs
            .unavailable
            .iter()
            .any(|u| &u.stage == stage && u.reason.starts_with("not run: "))
    });
    for stage in stages {
        let of: Vec<&crate::api::Unavailable> = inputs.unavailable.iter().filter(|u| u.stage == stage).collect();
        // the table escapes its cells
        t.row(vec![
            stage.clone(),
            of[0].reason.clone(),
            of.iter().map(|u| u.source.as_str()).collect::<Vec<_>>().join(", "),
        ]);
        let last = t.row_class.len() - 1;
        t.row_class[last] = "fail".into();
    }
    page.table(&t);
    page.end_section();
}

impl<'a> Page<'a> {
    fn new(provenance: &'a Provenance) -> Page<'a> {
        Page {
            provenance,
            body: String::new(),
            toc: Vec::new(),
            figures: BTreeMap::new(),
            left_out: Vec::new(),
        }
    }

    /// Draws a section; in a partial run, a section that cannot be drawn (an input it
    /// needs is unavailable) is taken back whole and replaced by a note saying why. In
    /// a complete run its error is the stage's.
    fn guarded<T>(
        &mut self,
        inputs: &Inputs,
        id: &str,
        title: &str,
        draw: impl FnOnce(&mut Self) -> Result<T, StageError>,
    ) -> Result<Option<T>, StageError> {
        // only a partial run takes a section back: what it had drawn before, by length,
        // and the figures' names (a section only adds figures)
        let before = inputs.is_partial().then(|| {
            (
                self.body.len(),
                self.toc.len(),
                self.figures.keys().cloned().collect::<Vec<String>>(),
            )
        });
        match (draw(self), before) {
            (Ok(v), _) => Ok(Some(v)),
            (Err(e), Some((body, toc, figures))) => {
                self.body.truncate(body);
                self.toc.truncate(toc);
                self.figures.retain(|name, _| figures.contains(name));
                self.section(
                    id,
                    title,
                    &format!(
                        "Not shown: {}. It needs the outputs of a stage that failed in this run (see <a href=\"#unavailable\">what this run could not show</a>).",
                        escape(&e.to_string())
                    ),
                );
                self.end_section();
                self.left_out.push(title.to_owned());
                Ok(None)
            }
            (Err(e), None) => Err(e),
        }
    }

    fn section(&mut self, id: &str, title: &str, lead: &str) {
        let _ = writeln!(self.body, "<section id=\"{id}\">\n<h2>{}</h2>", escape(title));
        if !lead.is_empty() {
            let _ = writeln!(self.body, "<p class=\"lead\">{lead}</p>");
        }
        self.toc.push((id.to_owned(), title.to_owned(), 2));
    }

    fn end_section(&mut self) {
        self.body.push_str("</section>\n");
    }

    fn heading(&mut self, id: &str, title: &str) {
        let _ = writeln!(self.body, "<h3 id=\"{id}\">{}</h3>", escape(title));
        self.toc.push((id.to_owned(), title.to_owned(), 3));
    }

    fn paragraph(&mut self, html: &str) {
        let _ = writeln!(self.body, "<p>{html}</p>");
    }

    /// Draws a figure: `id` names it on the page (`fig-<id>`) and as a file
    /// (`figure_<id>`); `sources` are the artifacts it read.
    fn figure(&mut self, id: &str, caption: &str, chart: &Chart, sources: &[&Table]) -> Result<(), StageError> {
        let (svg, drawn) = plot::draw(chart).map_err(|e| StageError::Invalid {
            artifact: format!(
                "figure {id} (from {})",
                sources.iter().map(|t| t.source.as_str()).collect::<Vec<_>>().join(", ")
            ),
            message: e.to_string(),
        })?;
        let labels: Vec<String> = sources.iter().map(|t| t.source.clone()).collect();
        self.body
            .push_str(&html::figure(&format!("fig-{id}"), caption, &svg, &drawn, &labels, self.provenance));
        self.figures.insert(format!("figure_{id}"), svg.into_bytes());
        Ok(())
    }

    fn table(&mut self, t: &HtmlTable) {
        self.body.push_str(&t.render(self.provenance));
    }

    /// The page, and the figures as files.
    fn finish(self, title: &str) -> (String, BTreeMap<String, Vec<u8>>) {
        let p = self.provenance;
        let mut out = String::with_capacity(self.body.len() + 20_000);
        let _ = write!(
            out,
            "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{}</title>\n<style>{}</style>\n</head>\n<body>\n<header>\n<h1>{}</h1>\n<p class=\"lead\">After J. Urda, <i>Wheel-rail contact force measurement. A comparison between distance laser and strain gauges measuring technology</i>, doctoral thesis, University of Seville, 2019, chapters 2 to 6. Made by stage <code>report</code> under key <code>{}</code> ({}); the key stands for every input below, so the page carries no date.</p>\n</header>\n<nav>\n<h2>Contents</h2>\n<ol>\n",
            escape(title),
            html::CSS,
            escape(title),
            escape(&p.key),
            escape(&p.engine)
        );
        for (id, t, level) in &self.toc {
            if *level == 2 {
                let _ = writeln!(out, "<li><a href=\"#{id}\">{}</a></li>", escape(t));
            }
        }
        out.push_str("</ol>\n</nav>\n<main>\n");
        out.push_str(&self.body);
        out.push_str("</main>\n");
        out.push_str(&footer(p));
        out.push_str("</body>\n</html>\n");
        (out, self.figures)
    }
}

/// The lock's keys: every stage whose output the page read, with its key and code.
fn footer(p: &Provenance) -> String {
    let mut stages: BTreeMap<&str, (&str, &str)> = BTreeMap::new();
    let mut data: Vec<(&str, &str)> = Vec::new();
    for i in &p.inputs {
        match &i.producer {
            Some(m) => {
                stages.insert(&m.stage, (&m.key, &m.code));
            }
            None => data.push((&i.source, &i.hash)),
        }
    }
    let mut out = String::from("<footer id=\"provenance\">\n<h2>Provenance</h2>\n");
    let _ = writeln!(
        out,
        "<p>This page: stage <code>report</code>, key <code>{}</code>, made by {}. The stage keys below are those of <code>pipeline.lock</code>; a key covers the stage's code, params and inputs, so the page can be re-derived bit for bit (<code>wheelrail audit --reproduce</code>).</p>",
        escape(&p.key),
        escape(&p.engine)
    );
    out.push_str("<div class=\"table\"><table class=\"keys\"><thead><tr><th>stage</th><th>key</th><th>code</th></tr></thead><tbody>\n");
    let _ = writeln!(
        out,
        "<tr><td><code>report</code></td><td><code>{}</code></td><td><code>{}</code></td></tr>",
        escape(&p.key),
        escape(&p.code)
    );
    for (stage, (key, code)) in &stages {
        let _ = writeln!(
            out,
            "<tr><td><code>{}</code></td><td><code>{}</code></td><td><code>{}</code></td></tr>",
            escape(stage),
            escape(key),
            escape(code)
        );
    }
    out.push_str("</tbody></table></div>\n");
    if !data.is_empty() {
        out.push_str("<div class=\"table\"><table><thead><tr><th>data file</th><th>blake3</th></tr></thead><tbody>\n");
        for (source, hash) in data {
            let _ = writeln!(
                out,
                "<tr><td><code>{}</code></td><td><code>{}</code></td></tr>",
                escape(source),
                escape(hash)
            );
        }
        out.push_str("</tbody></table></div>\n");
    }
    out.push_str("</footer>\n");
    out
}

fn line_chart(x_label: &str, panels: Vec<Panel>, shade: &[(f64, f64, f64)], panel_px: u32) -> Chart {
    Chart {
        x_label: x_label.into(),
        panels,
        shade: shade.to_vec(),
        panel_height_px: panel_px,
        grid_columns: 1,
        shared_y: false,
    }
}

fn panel(y_label: &str, series: Vec<Series>) -> Panel {
    Panel {
        y_label: y_label.into(),
        series,
    }
}

/// The curves to shade along s: circles darker than transitions.
struct TrackContext {
    curves: Vec<(f64, f64, f64)>,
    /// The curves from entry to exit (`track_tables::curve_spans`).
    spans: Vec<(f64, f64, f64)>,
}

/// Where calibration.fit's interval_method turns to the ensemble's part, which every
/// fit with realisations shares (the calibration's wording: should it change, the
/// cell shows the whole text).
const ENSEMBLE_METHOD_SEPARATOR: &str = ", on the ensemble's cost";

const CIRCLE_SHADE: f64 = 0.22;
const TRANSITION_SHADE: f64 = 0.09;

/// The curved sections of a track's horizontal rows: a circle where two rows carry the
/// same non-zero curvature, a transition where the curvature changes.
fn curve_shades(track: &Track) -> Vec<(f64, f64, f64)> {
    track
        .horizontal()
        .windows(2)
        .filter(|w| w[0].curvature_1_m != 0.0 || w[1].curvature_1_m != 0.0)
        .map(|w| {
            let circle = w[0].curvature_1_m == w[1].curvature_1_m;
            (w[0].s_m, w[1].s_m, if circle { CIRCLE_SHADE } else { TRANSITION_SHADE })
        })
        .collect()
}

fn read_initial_track(h: &Table, v: &Table) -> Result<Track, StageError> {
    let (s, k, c) = (
        f64_column(h, "initial_s_m")?,
        f64_column(h, "initial_curvature_1_m")?,
        f64_column(h, "initial_cant_mm")?,
    );
    let hrows: Vec<HorizontalRow> = (0..s.len())
        .map(|i| HorizontalRow {
            s_m: s[i],
            curvature_1_m: k[i],
            cant_mm: c[i],
        })
        .collect();
    let (vs, vr, vp) = (
        f64_column(v, "initial_s_m")?,
        f64_column(v, "initial_radius_m")?,
        f64_column(v, "initial_slope_rad")?,
    );
    let vrows: Vec<VerticalRow> = (0..vs.len())
        .map(|i| VerticalRow {
            s_m: vs[i],
            radius_m: vr[i],
            slope_rad: vp[i],
        })
        .collect();
    Track::new(&hrows, &vrows, track::DESIGN_GAUGE_M).map_err(|e| StageError::Invalid {
        artifact: format!("{} / {} (initial tables)", h.source, v.source),
        message: e.to_string(),
    })
}

/// Points of a track placed in F1 every `step_m` along it: (s, position).
fn placed(track: &Track, placement: &RigidTransform, step_m: f64) -> Vec<(f64, Vector3<f64>)> {
    let n = ((track.s_end() - track.s_start()) / step_m).ceil() as usize;
    (0..=n)
        .map(|i| track.s_start() + (i as f64 * step_m).min(track.s_end() - track.s_start()))
        .map(|s| (s, placement.apply(&track.position(s))))
        .collect()
}

fn track_section(page: &mut Page, inputs: &Inputs) -> Result<TrackContext, StageError> {
    let centre = inputs.one("centre_line")?;
    let h = inputs.one("horizontal")?;
    let v = inputs.one("vertical")?;
    let placement_t = inputs.one("placement")?;
    let residuals = inputs.one("residuals")?;
    let at_points = inputs.one("at_points")?;
    let rails = inputs.one("rails")?;
    let meter = inputs.one("meter")?;
    let fitted = crate::track_tables::read_track(h, v, track::DESIGN_GAUGE_M)?;
    let initial = read_initial_track(h, v)?;
    let placement = crate::track_tables::read_placement(placement_t)?;
    let curves = curve_shades(&fitted);

    page.section(
        "track",
        "Track (chapter 2)",
        "The survey's centre line, the ideal track fitted to it (Eq. 2.9), and the irregularities against it. Along the track, circular curves are shaded dark and transitions light (the optimised track's Table 2.5).",
    );
    // Fig. 2.29: plan view
    let (x, y) = (f64_column(centre, "x_m")?, f64_column(centre, "y_m")?);
    let opt = placed(&fitted, &placement, 0.25);
    let ini = placed(&initial, &placement, 0.25);
    let plan = line_chart(
        "x in F1 (m)",
        vec![panel(
            "y in F1 (m)",
            vec![
                Series::of("measured", colour::MEASURED, Style::Points, &x, &y),
                Series::new(
                    "optimised",
                    colour::SIMULATION,
                    Style::Line,
                    opt.iter().map(|(_, p)| (p.x, p.y)).collect(),
                ),
                Series::new(
                    "initial estimate",
                    colour::INITIAL,
                    Style::Dashed,
                    ini.iter().map(|(_, p)| (p.x, p.y)).collect(),
                ),
            ],
        )],
        &[],
        340,
    );
    page.figure(
        "2_29_centre_line",
        "<b>Figure 2.29.</b> Measured, optimised and initial estimation track centre lines, in the frame of the first station set-up (F1). The initial estimate (Table 2.4) is drawn with the optimised placement.",
        &plan,
        &[centre, h, placement_t],
    )?;
    let (rs, lat, vert) = (
        f64_column(residuals, "s_m")?,
        f64_column(residuals, "lateral_mm")?,
        f64_column(residuals, "vertical_mm")?,
    );
    let resid = line_chart(
        "s (m)",
        vec![
            panel("lateral (mm)", vec![Series::of("", colour::MEASURED, Style::Line, &rs, &lat)]),
            panel("vertical (mm)", vec![Series::of("", colour::MEASURED, Style::Line, &rs, &vert)]),
        ],
        &curves,
        180,
    );
    page.figure(
        "2_29_fit_residuals",
        "<b>Figures 2.29-2.30, residuals.</b> Distance of each measured centre point from the optimised centre line, in the track frame: what the fit of Eq. 2.9 minimises.",
        &resid,
        &[residuals],
    )?;
    // Fig. 2.30: heights, measured points placed at the s of their projection
    let order = i64_column(centre, "order_index")?;
    let z = f64_column(centre, "z_m")?;
    let s_of: BTreeMap<i64, f64> = i64_column(residuals, "order_index")?.into_iter().zip(rs.iter().copied()).collect();
    let measured_z: Vec<(f64, f64)> = order
        .iter()
        .zip(&z)
        .filter_map(|(o, z)| s_of.get(o).map(|s| (*s, z * 1e3)))
        .collect();
    let heights = line_chart(
        "s (m)",
        vec![panel(
            "height in F1 (mm)",
            vec![
                Series::new("measured", colour::MEASURED, Style::Points, measured_z),
                Series::new(
                    "optimised",
                    colour::SIMULATION,
                    Style::Line,
                    opt.iter().map(|(s, p)| (*s, p.z * 1e3)).collect(),
                ),
                Series::new(
                    "initial estimate",
                    colour::INITIAL,
                    Style::Dashed,
                    ini.iter().map(|(s, p)| (*s, p.z * 1e3)).collect(),
                ),
            ],
        )],
        &curves,
        PANEL_PX,
    );
    page.figure(
        "2_30_heights",
        "<b>Figure 2.30.</b> Measured, optimised and initial estimation centre-line heights.",
        &heights,
        &[centre, residuals, v, placement_t],
    )?;
    // irregularities at the measured points
    let ps = f64_column(at_points, "s_m")?;
    let one = |id: &str, caption: &str, column: &str, label: &str, page: &mut Page| -> Result<(), StageError> {
        let values = f64_column(at_points, column)?;
        let chart = line_chart(
            "s (m)",
            vec![panel(label, vec![Series::of("", colour::MEASURED, Style::Line, &ps, &values)])],
            &curves,
            200,
        );
        page.figure(id, caption, &chart, &[at_points])
    };
    one(
        "2_32_gauge",
        "<b>Figure 2.32.</b> Gauge irregularity: the measured gauge minus the measured mean, taken as nominal (thesis 2.6).",
        "gauge_mm",
        "gauge (mm)",
        page,
    )?;
    let (ms, tilt) = (f64_column(meter, "s_m")?, f64_column(meter, "tilt_deg")?);
    let roll: Vec<(f64, f64)> = opt.iter().map(|(s, _)| (*s, fitted.roll(*s).to_degrees())).collect();
    let cant = line_chart(
        "s (m)",
        vec![panel(
            "cant angle (deg)",
            vec![
                Series::of("inclinometer", colour::MEASURED, Style::Line, &ms, &tilt),
                Series::new("optimised track", colour::SIMULATION, Style::Line, roll),
            ],
        )],
        &curves,
        200,
    );
    page.figure(
        "2_33_cant_angle",
        "<b>Figure 2.33.</b> Track cant angle, positive with the left rail higher: the meter's inclinometer, and the optimised track's roll from its fitted cants.",
        &cant,
        &[meter, h],
    )?;
    one(
        "2_34_cross_level",
        "<b>Figure 2.34.</b> Cross level irregularity: h = sin(α) d (Eq. 2.10) minus the optimised track's cant.",
        "cross_level_mm",
        "cross level (mm)",
        page,
    )?;
    one(
        "2_36_alignment",
        "<b>Figure 2.36.</b> Alignment irregularity: lateral distance of the measured centre line from the optimised one (Eqs. 2.11-2.13).",
        "alignment_mm",
        "alignment (mm)",
        page,
    )?;
    one(
        "2_37_vertical_profile",
        "<b>Figure 2.37.</b> Vertical profile irregularity.",
        "vertical_mm",
        "vertical profile (mm)",
        page,
    )?;
    let gs = f64_column(rails, "s_m")?;
    let rail_chart = |left: &str, right: &str, label: &str| -> Result<Chart, StageError> {
        Ok(line_chart(
            "s (m)",
            vec![panel(
                label,
                vec![
                    Series::of("left rail", colour::GAUGES, Style::Line, &gs, &f64_column(rails, left)?),
                    Series::of("right rail", colour::MEASURED, Style::Line, &gs, &f64_column(rails, right)?),
                ],
            )],
            &curves,
            PANEL_PX,
        ))
    };
    page.figure(
        "2_38_rails_lateral",
        "<b>Figure 2.38.</b> Components y<sup>lir</sup> and y<sup>rir</sup> of the track irregularity (Eq. 2.1), on the simulation's uniform grid: each channel's Wiener estimate, the survey's noise per reading filtered out (irregularities.noise; docs/conventions.md 6).",
        &rail_chart("y_left_mm", "y_right_mm", "lateral (mm)")?,
        &[rails],
    )?;
    page.figure(
        "2_39_rails_vertical",
        "<b>Figure 2.39.</b> Components z<sup>lir</sup> and z<sup>rir</sup> of the track irregularity.",
        &rail_chart("z_left_mm", "z_right_mm", "vertical (mm)")?,
        &[rails],
    )?;

    // Tables 2.5 and 2.7 beside the thesis's
    let mut t25 = HtmlTable::new(
        "table-2-5",
        "<b>Table 2.5.</b> Optimised horizontal profile: this campaign beside the initial estimate (Table 2.4) and the thesis's result. A row's value holds at its s and varies linearly to the next row's.",
        &[
            "row", "initial", "fitted", "thesis", "initial", "fitted", "thesis", "initial", "fitted", "thesis",
        ],
    );
    t25.groups = vec![
        (String::new(), 1),
        ("s (m)".into(), 3),
        ("curvature (1/m)".into(), 3),
        ("cant (mm)".into(), 3),
    ];
    let (s, k, c) = (f64_column(h, "s_m")?, f64_column(h, "curvature_1_m")?, f64_column(h, "cant_mm")?);
    let (s0, k0, c0) = (
        f64_column(h, "initial_s_m")?,
        f64_column(h, "initial_curvature_1_m")?,
        f64_column(h, "initial_cant_mm")?,
    );
    for i in 0..s.len() {
        let thesis = track::THESIS_TABLE_2_5.get(i).copied();
        t25.row(vec![
            (i + 1).to_string(),
            num(Some(s0[i]), 3),
            num(Some(s[i]), 3),
            num(thesis.map(|t| t.0), 3),
            num(Some(k0[i]), 4),
            num(Some(k[i]), 4),
            num(thesis.map(|t| t.1), 4),
            num(Some(c0[i]), 2),
            num(Some(c[i]), 2),
            num(thesis.map(|t| t.2), 2),
        ]);
    }
    t25.sources = vec![h.source.clone()];
    t25.note = "The thesis's cant column as printed. Its 0 on the row that ends a circle (47.732 m) is the start of the exit transition, so the first curve keeps 1.3 mm to there (docs/conventions.md, section 2). The twin's track is not the thesis's, so the columns agree only in shape.".into();
    page.table(&t25);
    let mut t27 = HtmlTable::new(
        "table-2-7",
        "<b>Table 2.7.</b> Optimised vertical profile: vertex s, transition radius and slope, beside the initial estimate (Table 2.6) and the thesis's result.",
        &[
            "row", "initial", "fitted", "thesis", "initial", "fitted", "thesis", "initial", "fitted", "thesis",
        ],
    );
    t27.groups = vec![
        (String::new(), 1),
        ("vertex s (m)".into(), 3),
        ("transition radius (m)".into(), 3),
        ("slope (rad)".into(), 3),
    ];
    let (vs, vr, vp) = (f64_column(v, "s_m")?, f64_column(v, "radius_m")?, f64_column(v, "slope_rad")?);
    let (vs0, vr0, vp0) = (
        f64_column(v, "initial_s_m")?,
        f64_column(v, "initial_radius_m")?,
        f64_column(v, "initial_slope_rad")?,
    );
    let radius_se = optional_f64_column(v, "radius_se_m")?;
    let identifiable = bool_column(v, "radius_identifiable")?;
    let at_min = bool_column(v, "at_min_transition")?;
    let fitted_rows = bool_column(v, "fitted")?;
    // a fitted transition's radius with its 95 % interval, and whether the survey pins
    // it down (docs/conventions.md, section 2)
    let radius_cell = |i: usize| {
        if vr[i] == 0.0 || !fitted_rows[i] {
            return num(Some(vr[i]), 1);
        }
        let value = match radius_se[i] {
            Some(se) => format!("{} &plusmn; {}", num(Some(vr[i]), 1), num(Some(1.96 * se), 1)),
            None => format!(
                "{} <small>(no standard error: the fit's covariance is singular)</small>",
                num(Some(vr[i]), 1)
            ),
        };
        match (identifiable[i], at_min[i]) {
            (true, _) => value,
            (false, true) => format!("{value} <small>(shortest transition; not identifiable)</small>"),
            (false, false) => format!("{value} <small>(not identifiable)</small>"),
        }
    };
    for i in 0..vs.len() {
        let thesis = track::THESIS_TABLE_2_7.get(i).copied();
        t27.row(vec![
            (i + 1).to_string(),
            num(Some(vs0[i]), 2),
            num(Some(vs[i]), 2),
            num(thesis.map(|t| t.0), 2),
            num(Some(vr0[i]), 1),
            radius_cell(i),
            num(thesis.map(|t| t.1), 1),
            num(Some(vp0[i]), 5),
            num(Some(vp[i]), 5),
            num(thesis.map(|t| t.2), 5),
        ]);
    }
    t27.sources = vec![v.source.clone()];
    let unidentified = (0..vs.len())
        .filter(|&i| vr[i] != 0.0 && fitted_rows[i] && !identifiable[i])
        .count();
    t27.note = format!(
        "Fitted radii with their 95 % interval, the rail's irregularities along s counted as correlated errors. {unidentified} fitted transition radii are not identifiable (an interval wider than 15 % of the value): a transition of 0.3 to 0.6 m raises the rail by 1 to 3 mm along it, the vertical irregularities reach that size at those wavelengths, and the survey cannot tell the one from the other (docs/conventions.md, section 2). It does place where the grades meet (column middle of the vertical table) and the slopes. No transition is fitted shorter than the 0.2 m that 50 mm survey steps resolve."
    );
    page.table(&t27);

    let fs = inputs.one("fit_stats")?;
    let mut tf = HtmlTable::new(
        "table-fit",
        "The fit of Eq. 2.9, phase by phase (Levenberg-Marquardt).",
        &[
            "phase",
            "points",
            "parameters",
            "RMS initial (mm)",
            "RMS final (mm)",
            "iterations",
            "converged",
            "stop",
        ],
    );
    let (phase, pts, pars) = (str_column(fs, "phase")?, i64_column(fs, "points")?, i64_column(fs, "parameters")?);
    let (r0, r1, it) = (
        f64_column(fs, "rms_initial_mm")?,
        f64_column(fs, "rms_final_mm")?,
        i64_column(fs, "iterations")?,
    );
    let (conv, stop) = (bool_column(fs, "converged")?, str_column(fs, "stop_reason")?);
    for i in 0..phase.len() {
        tf.row(vec![
            phase[i].clone(),
            pts[i].to_string(),
            pars[i].to_string(),
            num(Some(r0[i]), 3),
            num(Some(r1[i]), 3),
            it[i].to_string(),
            if conv[i] { "yes".into() } else { "no".into() },
            stop[i].clone(),
        ]);
    }
    tf.sources = vec![fs.source.clone()];
    page.table(&tf);

    let q = inputs.one("quality")?;
    let mut tq = HtmlTable::new(
        "table-quality",
        "Track quality: standard deviation of each irregularity per wavelength band, EN 13848 D1 and D2 scaled 1:10.",
        &["irregularity", "band", "from (m)", "to (m)", "standard deviation (mm)"],
    );
    let (ch, band, lo, hi, sd) = (
        str_column(q, "channel")?,
        str_column(q, "band")?,
        f64_column(q, "min_wavelength_m")?,
        f64_column(q, "max_wavelength_m")?,
        f64_column(q, "std_mm")?,
    );
    for i in 0..ch.len() {
        tq.row(vec![
            ch[i].clone(),
            band[i].clone(),
            num(Some(lo[i]), 2),
            num(Some(hi[i]), 2),
            num(Some(sd[i]), 3),
        ]);
    }
    tq.sources = vec![q.source.clone()];
    page.table(&tq);
    let pk = inputs.one("peaks")?;
    let mut tp = HtmlTable::new(
        "table-peaks",
        "The largest irregularities, per channel.",
        &["irregularity", "rank", "s (m)", "value (mm)"],
    );
    let (pc, pr, ps2, pv) = (
        str_column(pk, "channel")?,
        i64_column(pk, "rank")?,
        f64_column(pk, "s_m")?,
        f64_column(pk, "value_mm")?,
    );
    for i in 0..pc.len() {
        tp.row(vec![pc[i].clone(), pr[i].to_string(), num(Some(ps2[i]), 2), num(Some(pv[i]), 3)]);
    }
    tp.sources = vec![pk.source.clone()];
    page.table(&tp);
    page.end_section();
    Ok(TrackContext {
        curves,
        spans: crate::track_tables::curve_spans(&fitted),
    })
}

/// Rows of a table whose `key` column equals `value`.
fn rows_where_i64(t: &Table, key: &str, value: i64) -> Result<Vec<usize>, StageError> {
    Ok(i64_column(t, key)?
        .iter()
        .enumerate()
        .filter(|(_, v)| **v == value)
        .map(|(i, _)| i)
        .collect())
}

fn pick(values: &[f64], rows: &[usize]) -> Vec<f64> {
    rows.iter().map(|&i| values[i]).collect()
}

/// Points sorted by x (a model line drawn over scattered tests).
fn sorted(mut points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    points
}

fn wheelset_section(page: &mut Page, inputs: &Inputs) -> Result<(), StageError> {
    page.section(
        "wheelset",
        "Wheelset (chapters 3 and 4)",
        "The bench calibration of the dynamometric wheelset: the strain gauges against the FEM, their sensitivity to the vertical load and to the contact point, the lasers against K<sub>FEM</sub>, the suspension springs, and the web roughness the lasers see.",
    );
    // Fig. 3.23
    let fb = inputs.one("fem_vs_bench")?;
    let tests = i64_column(fb, "test")?;
    let first_test = tests.iter().copied().min().ok_or_else(|| StageError::Empty {
        artifact: fb.source.clone(),
    })?;
    let rows = rows_where_i64(fb, "test", first_test)?;
    let angle = f64_column(fb, "wheel_angle_deg")?[rows[0]];
    let (bridge, load, bench, fem) = (
        i64_column(fb, "bridge")?,
        f64_column(fb, "load_lateral_n")?,
        f64_column(fb, "strain_bench_ue")?,
        f64_column(fb, "strain_fem_ue")?,
    );
    let mut bridges: Vec<i64> = rows.iter().map(|&i| bridge[i]).collect();
    bridges.sort();
    bridges.dedup();
    let mut series = Vec::new();
    for (n, b) in bridges.iter().enumerate() {
        let r: Vec<usize> = rows.iter().copied().filter(|&i| bridge[i] == *b).collect();
        let c = colour::EXTRA[n % colour::EXTRA.len()];
        series.push(Series::of(
            format!("bridge {b}, bench"),
            c,
            Style::Line,
            &pick(&load, &r),
            &pick(&bench, &r),
        ));
        series.push(Series::of(
            format!("bridge {b}, FEM"),
            c,
            Style::Dashed,
            &pick(&load, &r),
            &pick(&fem, &r),
        ));
    }
    page.figure(
        "3_23_fem_vs_bench",
        &format!("<b>Figure 3.23.</b> FEM experimental validation: radial strain of each bridge under a lateral load on the central point of the tread (test {first_test}, wheel at {angle:.0} deg); solid the bench, dashed the FEM."),
        &line_chart("lateral load (N)", vec![panel("strain (µε)", series)], &[], 320),
        &[fb],
    )?;
    // Fig. 3.24: one bridge under each vertical load
    let vl = inputs.one("vertical_load")?;
    let (vb, vfz, vfy, ve) = (
        i64_column(vl, "bridge")?,
        f64_column(vl, "load_vertical_n")?,
        f64_column(vl, "load_lateral_n")?,
        f64_column(vl, "strain_ue")?,
    );
    let vtest = i64_column(vl, "test")?;
    // the bridge that reads the most, where a vertical-load effect would show most
    let loudest = {
        let mut by: BTreeMap<i64, f64> = BTreeMap::new();
        for i in 0..vb.len() {
            *by.entry(vb[i]).or_default() += ve[i].abs();
        }
        by.into_iter().max_by(|a, b| a.1.total_cmp(&b.1)).map(|(b, _)| b).unwrap_or(1)
    };
    let mut vtests: Vec<i64> = vtest.clone();
    vtests.sort();
    vtests.dedup();
    let mut series = Vec::new();
    for (n, t) in vtests.iter().enumerate() {
        let r: Vec<usize> = (0..vb.len()).filter(|&i| vtest[i] == *t && vb[i] == loudest).collect();
        let fz = pick(&vfz, &r).iter().sum::<f64>() / r.len().max(1) as f64;
        series.push(Series::of(
            format!("Fz {} N", num(Some(fz), 0)),
            colour::EXTRA[n % colour::EXTRA.len()],
            Style::Line,
            &pick(&vfy, &r),
            &pick(&ve, &r),
        ));
    }
    page.figure(
        "3_24_vertical_load",
        &format!("<b>Figure 3.24.</b> Effect of the normal load applied on the wheel: bridge {loudest} against the lateral load, once per vertical load. The lines lie on one another: the bridges do not read the vertical load."),
        &line_chart("lateral load (N)", vec![panel("strain (µε)", series)], &[], 280),
        &[vl],
    )?;
    // Figs. 3.28 and 4.9: the contact point
    let cp = inputs.one("contact_point")?;
    let (cpp, cfy, cstrain) = (
        str_column(cp, "contact_point")?,
        f64_column(cp, "load_lateral_n")?,
        f64_column(cp, "strain_ue")?,
    );
    let (up, low) = (f64_column(cp, "deflection_upper_um")?, f64_column(cp, "deflection_lower_um")?);
    let cbridge = i64_column(cp, "bridge")?.first().copied().unwrap_or(0);
    let mut points_seen: Vec<String> = cpp.clone();
    points_seen.dedup();
    let mut gauges = Vec::new();
    let mut lasers = Vec::new();
    for (n, p) in points_seen.iter().enumerate() {
        let r: Vec<usize> = (0..cpp.len()).filter(|&i| cpp[i] == *p).collect();
        let c = colour::EXTRA[n % colour::EXTRA.len()];
        gauges.push(Series::of(p.clone(), c, Style::Line, &pick(&cfy, &r), &pick(&cstrain, &r)));
        lasers.push(Series::of(format!("{p}, upper"), c, Style::Line, &pick(&cfy, &r), &pick(&up, &r)));
        lasers.push(Series::of(
            format!("{p}, lower"),
            c,
            Style::Dashed,
            &pick(&cfy, &r),
            &pick(&low, &r),
        ));
    }
    page.figure(
        "3_28_contact_point_gauges",
        &format!("<b>Figure 3.28.</b> Influence of the contact point on the radial strain: bridge {cbridge} with a constant vertical load and a variable lateral load at P1, P2 and P3."),
        &line_chart("lateral load (N)", vec![panel("strain (µε)", gauges)], &[], 280),
        &[cp],
    )?;
    // Figs. 4.6 and 4.7: the springs
    let sp = inputs.one("spring_points")?;
    let (side, force, defl, fit) = (
        str_column(sp, "side")?,
        f64_column(sp, "box_force_n")?,
        f64_column(sp, "deflection_mm")?,
        f64_column(sp, "fitted_mm")?,
    );
    for (id, which, number) in [("4_6_springs_right", "right", "4.6"), ("4_7_springs_left", "left", "4.7")] {
        let r: Vec<usize> = (0..side.len()).filter(|&i| side[i] == which).collect();
        let chart = line_chart(
            "force on the axle box (N)",
            vec![panel(
                "deflection (mm)",
                vec![
                    Series::of(
                        "vertical laser",
                        colour::MEASURED,
                        Style::Points,
                        &pick(&force, &r),
                        &pick(&defl, &r),
                    ),
                    Series::new(
                        "fitted springs",
                        colour::SIMULATION,
                        Style::Line,
                        sorted(pick(&force, &r).into_iter().zip(pick(&fit, &r)).collect()),
                    ),
                ],
            )],
            &[],
            240,
        );
        page.figure(
            id,
            &format!("<b>Figure {number}.</b> {} side vertical laser calibration: the suspension's deflection under added weights, and the line of the fitted spring stiffness.", if which == "right" { "Right" } else { "Left" }),
            &chart,
            &[sp],
        )?;
    }
    // Fig. 4.8: lateral deflection against K_FEM
    let ld = inputs.one("laser_deflection")?;
    let lfy = f64_column(ld, "load_lateral_n")?;
    let (u, l) = (f64_column(ld, "upper_minus_central_um")?, f64_column(ld, "lower_minus_central_um")?);
    let (fu, fl) = (
        f64_column(ld, "fem_upper_minus_central_um")?,
        f64_column(ld, "fem_lower_minus_central_um")?,
    );
    let chart = line_chart(
        "lateral load (N)",
        vec![panel(
            "deflection (µm)",
            vec![
                Series::of("upper minus central, bench", colour::GAUGES, Style::Points, &lfy, &u),
                Series::new(
                    "upper minus central, FEM",
                    colour::GAUGES,
                    Style::Dashed,
                    sorted(lfy.iter().copied().zip(fu).collect()),
                ),
                Series::of("lower minus central, bench", colour::MEASURED, Style::Points, &lfy, &l),
                Series::new(
                    "lower minus central, FEM",
                    colour::MEASURED,
                    Style::Dashed,
                    sorted(lfy.iter().copied().zip(fl).collect()),
                ),
            ],
        )],
        &[],
        280,
    );
    page.figure(
        "4_8_laser_deflection",
        "<b>Figure 4.8.</b> Lateral deflection of the web against the applied lateral load, experimental validation: the lasers on the bench (points) and the FEM's deflection shape with K<sub>FEM</sub> (dashed), every test.",
        &chart,
        &[ld],
    )?;
    page.figure(
        "4_9_contact_point_lasers",
        "<b>Figure 4.9.</b> Influence of the contact point on the lateral lasers: the deflection read by the upper and lower lasers with the load at P1, P2 and P3.",
        &line_chart("lateral load (N)", vec![panel("deflection (µm)", lasers)], &[], 280),
        &[cp],
    )?;
    // roughness: the second spin before and after the correction
    let rt = inputs.one("roughness_trace")?;
    let sample: Vec<f64> = i64_column(rt, "sample")?.iter().map(|&v| v as f64).collect();
    let mut panels = Vec::new();
    for laser in ["upper", "central", "lower"] {
        panels.push(panel(
            &format!("{laser} laser (µm)"),
            vec![
                Series::of(
                    "raw",
                    colour::INITIAL,
                    Style::Line,
                    &sample,
                    &f64_column(rt, &format!("raw_{laser}_um"))?,
                ),
                Series::of(
                    "corrected",
                    colour::GAUGES,
                    Style::Line,
                    &sample,
                    &f64_column(rt, &format!("corrected_{laser}_um"))?,
                ),
            ],
        ));
    }
    page.figure(
        "4_17_roughness_correction",
        "<b>Figures 4.17-4.19.</b> Each lateral laser on the second, held-out spin of the unloaded wheel, raw and with the roughness pattern of the first spin removed (thesis 4.4).",
        &line_chart("sample", panels, &[], SMALL_PANEL_PX + 20),
        &[rt],
    )?;

    let bs = inputs.one("bench_summary")?;
    let mut tb = HtmlTable::new("table-bench", "The bench calibration in numbers.", &["quantity", "value", "unit"]);
    let (bq, bv, bu) = (str_column(bs, "quantity")?, f64_column(bs, "value")?, str_column(bs, "unit")?);
    for i in 0..bq.len() {
        let decimals = if bv[i].abs() >= 1e4 { 0 } else { 3 };
        tb.row(vec![bq[i].clone(), num(Some(bv[i]), decimals), bu[i].clone()]);
    }
    tb.sources = vec![bs.source.clone()];
    tb.note = "The thesis gives about ±2.5 N (4 %) for the strain gauges' contact-point uncertainty (3.3.3).".into();
    page.table(&tb);
    let sp2 = inputs.one("springs")?;
    let mut ts = HtmlTable::new(
        "table-springs",
        "Suspension springs from the weight test (4.3), against the test machine's value.",
        &[
            "side",
            "stiffness per spring (N/mm)",
            "test machine (N/mm)",
            "difference (%)",
            "fit RMS (µm)",
        ],
    );
    let (ss, sk, sm, sd, sr) = (
        str_column(sp2, "side")?,
        f64_column(sp2, "stiffness_per_spring_n_per_mm")?,
        f64_column(sp2, "test_machine_n_per_mm")?,
        f64_column(sp2, "difference_percent")?,
        f64_column(sp2, "fit_rms_um")?,
    );
    for i in 0..ss.len() {
        ts.row(vec![
            ss[i].clone(),
            num(Some(sk[i]), 2),
            num(Some(sm[i]), 2),
            num(Some(sd[i]), 2),
            num(Some(sr[i]), 3),
        ]);
    }
    ts.sources = vec![sp2.source.clone()];
    page.table(&ts);
    let rc = inputs.one("roughness_check")?;
    let mut tr = HtmlTable::new(
        "table-roughness",
        "Roughness correction on the second spin: RMS of each laser before and after.",
        &["laser", "raw RMS (µm)", "corrected RMS (µm)", "smoothing RMS (µm)"],
    );
    let (rl, rr, rcor, rsm) = (
        str_column(rc, "laser")?,
        f64_column(rc, "raw_rms_um")?,
        f64_column(rc, "corrected_rms_um")?,
        f64_column(rc, "smoothing_rms_um")?,
    );
    for i in 0..rl.len() {
        tr.row(vec![
            rl[i].clone(),
            num(Some(rr[i]), 2),
            num(Some(rcor[i]), 2),
            num(Some(rsm[i]), 3),
        ]);
    }
    tr.sources = vec![rc.source.clone()];
    page.table(&tr);
    page.end_section();
    Ok(())
}

use crate::api::of_experiment;

/// The thesis's figure numbers for one of its six runs (6.1.2): normal force, and the
/// velocity profile and first IMU figure where the thesis draws them (runs 3 and 6).
struct ThesisFigures {
    normal: Option<u32>,
    velocity: Option<u32>,
    imu_box: Option<u32>,
}

fn thesis_figures(experiment: Option<i64>) -> ThesisFigures {
    let normal = match experiment {
        Some(n @ 1..=3) => Some(20 + 3 * (n as u32 - 1)),
        Some(n @ 4..=6) => Some(42 + 3 * (n as u32 - 4)),
        _ => None,
    };
    let (velocity, imu_box) = match experiment {
        Some(3) => (Some(6), Some(7)),
        Some(6) => (Some(29), Some(30)),
        _ => (None, None),
    };
    ThesisFigures { normal, velocity, imu_box }
}

/// "Figure 6.20" where the thesis has one for this run, else "As Figure 6.20".
fn number(own: Option<u32>, like: u32) -> String {
    match own {
        Some(n) => format!("<b>Figure 6.{n}.</b>"),
        None => format!("<b>As Figure 6.{like}.</b>"),
    }
}

fn runs_section(page: &mut Page, inputs: &Inputs, track: &TrackContext) -> Result<(), StageError> {
    let sims = inputs.many_or_none("sim_summary");
    let (odometry, imu, forces) = (
        inputs.many_or_none("run_odometry"),
        inputs.many_or_none("run_imu"),
        inputs.many_or_none("run_forces"),
    );
    let (summaries, sections) = (inputs.many_or_none("run_summary"), inputs.many_or_none("run_sections"));
    if forces.is_empty() || odometry.is_empty() || imu.is_empty() {
        // a campaign of simulations only (no logger): the chapter says so and the page
        // goes on with what the campaign has
        page.section(
            "runs",
            "Runs on the track (chapter 6)",
            "This campaign has no measured run: no experiment has a <code>log</code>, so the figures of chapter 6 (6.6-6.50), which draw each measured run against the models, are not drawn. Table 6.2 below gives the simulated experiments. Give a measured experiment its logger directory (<code>log: runs/&lt;id&gt;</code>) to draw it.",
        );
        page.end_section();
        return Ok(());
    }
    page.section(
        "runs",
        "Runs on the track (chapter 6)",
        "Each measured experiment (its logger, through <code>track_run</code>) against both computational models at the run's measured speed, as the thesis compares them: the reduced model of 5.2 (<code>simulation</code>) and the full 3D model of 5.3 (<code>simulation_3d</code>), along the track; curves shaded. The instrumented wheel is the front left.",
    );
    let sim_forces = inputs.many_or_none("sim_forces");
    let sim_motion = inputs.many_or_none("sim_motion");
    let sim_3d_forces = inputs.many_or_none("sim_3d_forces");
    let sim_3d_motion = inputs.many_or_none("sim_3d_motion");
    let mut differences: Vec<ModelDifference> = Vec::new();
    // experiments without a log (a sweep's, say) are in Table 6.2, not drawn one by one
    let simulated_only: Vec<String> = sims
        .iter()
        .filter_map(|t| str_column(t, "experiment").ok()?.first().cloned())
        .filter(|id| of_experiment(forces, id).is_none())
        .collect();
    if !simulated_only.is_empty() {
        page.paragraph(&format!(
            "Simulated only (no log), in Table 6.2 and not drawn here: {}.",
            simulated_only
                .iter()
                .map(|id| format!("<code>{}</code>", escape(id)))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    for summary in sims {
        let id = str_column(summary, "experiment")?.first().cloned().unwrap_or_default();
        if simulated_only.contains(&id) {
            continue;
        }
        let direction = str_column(summary, "direction")?.first().cloned().unwrap_or_default();
        let speed = f64_column(summary, "mean_speed_m_s")?.first().copied().unwrap_or(f64::NAN);
        let thesis_n = optional_i64_column(summary, "thesis_experiment")?.first().copied().flatten();
        let numbers = thesis_figures(thesis_n);
        let label = match thesis_n {
            Some(n) => format!("{id}: {direction} at {speed} m/s (the thesis's experiment {n})"),
            None => format!("{id}: {direction} at {speed} m/s (no run of the thesis at this direction and speed)"),
        };
        page.heading(&format!("run-{id}"), &label);
        let missing = |stage: &str, what: &str| StageError::Invalid {
            artifact: format!("{stage}@{id}"),
            message: format!("no {what} among the report's inputs"),
        };
        let sf = of_experiment(sim_forces, &id).ok_or_else(|| missing("simulation", "forces"))?;
        let sm = of_experiment(sim_motion, &id).ok_or_else(|| missing("simulation", "motion"))?;
        // the full 3D model, where the pipeline runs it
        let full = match (of_experiment(sim_3d_forces, &id), of_experiment(sim_3d_motion, &id)) {
            (Some(forces), Some(motion)) => Some(FullRun {
                forces_s: f64_column(forces, "s_front_m")?,
                motion_s: f64_column(motion, "s_front_m")?,
                forces,
                motion,
            }),
            _ => None,
        };
        let full_series = |table: FullTable, column: &str| -> Result<Option<Series>, StageError> {
            full.as_ref().map(|f| f.series(table, column)).transpose()
        };
        // an experiment with forces is a measured run: its odometry and IMUs are there too
        let f = of_experiment(forces, &id).ok_or_else(|| missing("track_run", "forces"))?;
        let o = of_experiment(odometry, &id).ok_or_else(|| missing("track_run", "odometry"))?;
        let i = of_experiment(imu, &id).ok_or_else(|| missing("track_run", "imu"))?;
        let (sim_s, sim_speed) = (f64_column(sf, "s_front_m")?, f64_column(sf, "speed_m_s")?);
        let sim_motion_s = f64_column(sm, "s_front_m")?;
        // velocity
        let series = vec![
            Series::of(
                "measured (odometer)",
                colour::MEASURED,
                Style::Line,
                &f64_column(o, "s_m")?,
                &f64_column(o, "speed_m_s")?,
            ),
            Series::of("imposed (both models)", colour::SIMULATION, Style::Dashed, &sim_s, &sim_speed),
        ];
        let sources = [o, sf];
        page.figure(
            &format!("{id}_velocity"),
            &format!(
                "{} Velocity profile of {id} ({direction}), against the front wheelset's s.",
                number(numbers.velocity, 6)
            ),
            &line_chart("s (m)", vec![panel("speed (m/s)", series)], &track.curves, 220),
            &sources,
        )?;
        // both IMUs
        for (imu_name, columns_prefix, sim_prefix, first, like, what) in [
            ("imu_box", "box", "imu_box", numbers.imu_box, 7, "instrumented wheelset (axle box)"),
            ("imu_frame", "frame", "imu_frame", numbers.imu_box.map(|n| n + 6), 13, "bogie frame"),
        ] {
            let imu_s = f64_column(i, "s_m")?;
            let mut panels = Vec::new();
            for (q, y_label) in IMU_QUANTITIES {
                let series = vec![
                    Series::of(
                        "measured",
                        colour::MEASURED,
                        Style::Line,
                        &imu_s,
                        &f64_column(i, &format!("{columns_prefix}_{q}"))?,
                    ),
                    Series::of(
                        "reduced model",
                        colour::SIMULATION,
                        Style::Line,
                        &sim_motion_s,
                        &f64_column(sm, &format!("{sim_prefix}_{q}"))?,
                    ),
                ];
                let mut series = series;
                let column = format!("{sim_prefix}_{q}");
                series.extend(full_series(FullTable::Motion, &column)?);
                panels.push(panel(y_label, series));
            }
            let mut sources = vec![i, sm];
            sources.extend(full.as_ref().map(|f| f.motion));
            let numbers_text = match first {
                Some(n) => format!("<b>Figures 6.{n}-6.{}.</b>", n + 5),
                None => format!("<b>As Figures 6.{like}-6.{}.</b>", like + 5),
            };
            // accelerations on the left, angular velocities on the right
            let panels = (0..3).flat_map(|k| [panels[k].clone(), panels[k + 3].clone()]).collect();
            let chart = Chart {
                grid_columns: 2,
                ..line_chart("s (m)", panels, &track.curves, 190)
            };
            page.figure(
                &format!("{id}_{imu_name}"),
                &format!(
                    "{numbers_text} Accelerations (left) and angular velocities (right) of the {what}, measured and by both models, for {id}."
                ),
                &chart,
                &sources,
            )?;
        }
        // normal force
        let sim_normal = f64_column(sf, "front_left_normal_n")?;
        let sim_lateral = f64_column(sf, "front_left_lateral_n")?;
        let s = f64_column(f, "s_m")?;
        // a null (a saturated or rejected sample) breaks the line
        let nan = |v: Vec<Option<f64>>| -> Vec<f64> { v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect() };
        let normal = nan(optional_f64_column(f, "normal_suspension_n")?);
        let gauges = nan(optional_f64_column(f, "lateral_gauges_n")?);
        let lasers = nan(optional_f64_column(f, "lateral_lasers_n")?);
        let mut series = vec![
            Series::of("suspension (vertical lasers)", colour::MEASURED, Style::Line, &s, &normal),
            Series::of("reduced model", colour::SIMULATION, Style::Line, &sim_s, &sim_normal),
        ];
        series.extend(full_series(FullTable::Forces, "front_left_normal_n")?);
        let mut sources = vec![f, sf];
        sources.extend(full.as_ref().map(|f| f.forces));
        page.figure(
            &format!("{id}_normal_force"),
            &format!(
                "{} Normal force on the instrumented wheel, {id}: methods comparison.",
                number(numbers.normal, 20)
            ),
            &line_chart("s (m)", vec![panel("normal force (N)", series)], &track.curves, PANEL_PX),
            &sources,
        )?;
        // lateral force, together and apart; the noisier lasers first, under the gauges
        let simulated = Series::of("reduced model", colour::SIMULATION, Style::Line, &sim_s, &sim_lateral);
        let simulated_3d = full_series(FullTable::Forces, "front_left_lateral_n")?;
        // each model's ensemble over the second curve: its least and largest force
        let band = |slot: &str, name: &str, colour: plotters::style::RGBColor| -> Result<Vec<Series>, StageError> {
            let Some(b) = of_experiment(inputs.many_or_none(slot), &id) else {
                return Ok(Vec::new());
            };
            let s = f64_column(b, "s_front_m")?;
            let members = i64_column(b, "members")?;
            if members.iter().all(|m| *m <= 1) {
                return Ok(Vec::new());
            }
            Ok(vec![
                Series::of(
                    format!("{name}, ensemble range"),
                    colour,
                    Style::Dashed,
                    &s,
                    &f64_column(b, "front_left_lateral_min_n")?,
                ),
                Series::of("", colour, Style::Dashed, &s, &f64_column(b, "front_left_lateral_max_n")?),
            ])
        };
        let (band_reduced, band_3d) = (
            band("sim_band", "reduced", colour::SIMULATION)?,
            band("sim_3d_band", "full 3D", colour::SIMULATION_3D)?,
        );
        let by_gauges = Series::of("strain gauges", colour::GAUGES, Style::Line, &s, &gauges);
        let by_lasers = Series::of("lasers", colour::LASERS, Style::Line, &s, &lasers);
        let mut together = vec![by_lasers.clone(), by_gauges.clone(), simulated.clone()];
        together.extend(simulated_3d.clone());
        let mut apart = vec![panel("reduced model (N)", std::iter::once(simulated).chain(band_reduced).collect())];
        apart.extend(simulated_3d.map(|s| panel("full 3D model (N)", std::iter::once(s).chain(band_3d).collect())));
        apart.push(panel("strain gauges (N)", vec![by_gauges]));
        apart.push(panel("lasers (N)", vec![by_lasers]));
        if let Some(f) = &full {
            differences.push(ModelDifference::of(&id, sf, f.forces, &sim_s, &f.forces_s, &track.spans)?);
        }
        page.figure(
            &format!("{id}_lateral_force"),
            &format!(
                "{} Lateral force on the instrumented wheel, {id}: the strain gauges, the lasers and both models on one chart.",
                number(numbers.normal.map(|n| n + 1), 21)
            ),
            &line_chart("s (m)", vec![panel("lateral force (N)", together)], &track.curves, 280),
            &sources,
        )?;
        let chart = Chart {
            shared_y: true,
            ..line_chart("s (m)", apart, &track.curves, SMALL_PANEL_PX + 10)
        };
        page.figure(
            &format!("{id}_lateral_force_apart"),
            &format!(
                "{} The same lateral forces, each on its own chart, on one scale.",
                number(numbers.normal.map(|n| n + 2), 22)
            ),
            &chart,
            &sources,
        )?;
        // the run in numbers
        if let (Some(sum), Some(sec)) = (of_experiment(summaries, &id), of_experiment(sections, &id)) {
            let mut t = HtmlTable::new(
                &format!("table-{id}-sections"),
                &format!("{id} section by section: mean and peak lateral force by both methods, mean normal force."),
                &["section", "from (m)", "to (m)", "samples", "mean", "peak", "mean", "peak", "mean"],
            );
            t.groups = vec![
                (String::new(), 4),
                ("lateral, gauges (N)".into(), 2),
                ("lateral, lasers (N)".into(), 2),
                ("normal (N)".into(), 1),
            ];
            let cols = [
                "mean_lateral_gauges_n",
                "peak_lateral_gauges_n",
                "mean_lateral_lasers_n",
                "peak_lateral_lasers_n",
                "mean_normal_suspension_n",
            ];
            let (name, from, to, n) = (
                str_column(sec, "section")?,
                f64_column(sec, "from_m")?,
                f64_column(sec, "to_m")?,
                i64_column(sec, "samples")?,
            );
            let values: Vec<Vec<Option<f64>>> = cols.iter().map(|c| optional_f64_column(sec, c)).collect::<Result<_, _>>()?;
            for i in 0..name.len() {
                let mut row = vec![name[i].clone(), num(Some(from[i]), 2), num(Some(to[i]), 2), n[i].to_string()];
                row.extend(values.iter().map(|v| num(v[i], 2)));
                t.row(row);
            }
            let magnets =
                |c: &str| -> Result<String, StageError> { Ok(i64_column(sum, c)?.first().map(|v| v.to_string()).unwrap_or_default()) };
            t.note = format!(
                "Beacons: {} magnets passed, {} read, {} missed, {} read twice. Spikes rejected: {}; saturated samples left out: {}.",
                magnets("magnets_passed")?,
                magnets("magnets_read")?,
                magnets("magnets_missed")?,
                magnets("doubled_readings")?,
                magnets("spikes")?,
                magnets("saturated_samples")?
            );
            t.sources = vec![sec.source.clone(), sum.source.clone()];
            page.table(&t);
        }
    }
    if !differences.is_empty() {
        models_table(page, &differences, &track.spans, inputs.one("table_6_2")?)?;
    }
    page.end_section();
    Ok(())
}

/// One run of the full 3D model: its forces and motion, with their s columns.
struct FullRun<'a> {
    forces: &'a Table,
    motion: &'a Table,
    forces_s: Vec<f64>,
    motion_s: Vec<f64>,
}

#[derive(Clone, Copy)]
enum FullTable {
    Forces,
    Motion,
}

impl FullRun<'_> {
    /// A column of its forces or motion against s, drawn as the full 3D model.
    fn series(&self, table: FullTable, column: &str) -> Result<Series, StageError> {
        let (t, s) = match table {
            FullTable::Forces => (self.forces, &self.forces_s),
            FullTable::Motion => (self.motion, &self.motion_s),
        };
        Ok(Series::of(
            "full 3D model",
            colour::SIMULATION_3D,
            Style::Line,
            s,
            &f64_column(t, column)?,
        ))
    }
}

/// How far the full 3D model's forces on the instrumented wheel depart from the
/// reduced model's in one run: the second-curve means (Table 6.2's window) and, over
/// each curve from entry to exit, the RMS difference of the lateral and normal forces
/// (both models are sampled at the same times, so sample against sample).
struct ModelDifference {
    experiment: String,
    second_curve_n: [f64; 2],
    /// Per curve: RMS difference of the lateral and of the normal force (N).
    per_curve: Vec<[f64; 2]>,
    sources: [String; 2],
}

impl ModelDifference {
    fn of(
        id: &str,
        reduced: &Table,
        full: &Table,
        s_reduced: &[f64],
        s_full: &[f64],
        spans: &[(f64, f64, f64)],
    ) -> Result<ModelDifference, StageError> {
        let n = s_reduced.len().min(s_full.len());
        let cols = |t: &Table| -> Result<[Vec<f64>; 2], StageError> {
            Ok([f64_column(t, "front_left_lateral_n")?, f64_column(t, "front_left_normal_n")?])
        };
        let (r, f) = (cols(reduced)?, cols(full)?);
        let rms = |from: f64, to: f64, k: usize| {
            let d: Vec<f64> = (0..n)
                .filter(|&i| (from..=to).contains(&s_reduced[i]))
                .map(|i| r[k][i] - f[k][i])
                .collect();
            (d.iter().map(|x| x * x).sum::<f64>() / d.len().max(1) as f64).sqrt()
        };
        let mean = |t: &[f64], s: &[f64], (from, to): (f64, f64)| {
            let v: Vec<f64> = (0..t.len().min(s.len()))
                .filter(|&i| (from..=to).contains(&s[i]))
                .map(|i| t[i])
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let window = spans.iter().find(|sp| sp.2 > 0.0).map_or((f64::NAN, f64::NAN), |sp| (sp.0, sp.1));
        // Table 6.2's own window, the second curve's core, is in the summaries; here the
        // whole second curve as the per-curve columns take it
        Ok(ModelDifference {
            experiment: id.to_owned(),
            second_curve_n: [mean(&r[0], s_reduced, window), mean(&f[0], s_full, window)],
            per_curve: spans.iter().map(|sp| [rms(sp.0, sp.1, 0), rms(sp.0, sp.1, 1)]).collect(),
            sources: [reduced.source.clone(), full.source.clone()],
        })
    }
}

fn models_table(page: &mut Page, differences: &[ModelDifference], spans: &[(f64, f64, f64)], table_6_2: &Table) -> Result<(), StageError> {
    page.heading("models", "The two models against each other");
    let mut header: Vec<String> = [
        "experiment",
        "reduced",
        "full 3D",
        "3D - reduced",
        "reduced",
        "full 3D",
        "3D - reduced",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut groups = vec![
        (String::new(), 1),
        ("Table 6.2: second curve's core, ensembles' mean (N)".to_owned(), 3),
        ("whole second curve, member 0 (N)".to_owned(), 3),
    ];
    let ids = str_column(table_6_2, "experiment")?;
    let col = |c: &str| optional_f64_column(table_6_2, c);
    let (reduced, reduced_se, full, full_se) = (
        f64_column(table_6_2, "simulation_n")?,
        col("simulation_se_n")?,
        col("simulation_3d_n")?,
        col("simulation_3d_se_n")?,
    );
    for k in 0..spans.len() {
        header.push("lateral".into());
        header.push("normal".into());
        groups.push((format!("curve {}, RMS difference (N)", k + 1), 2));
    }
    let header_refs: Vec<&str> = header.iter().map(String::as_str).collect();
    let curves: Vec<String> = spans
        .iter()
        .enumerate()
        .map(|(k, sp)| format!("curve {} over s {:.1}-{:.1} m", k + 1, sp.0, sp.1))
        .collect();
    let mut t = HtmlTable::new(
        "table-models",
        &format!(
            "How far the full 3D model's forces on the instrumented wheel depart from the reduced model's, run by run ({}).",
            curves.join(", ")
        ),
        &header_refs,
    );
    t.groups = groups;
    let mut resolved = 0;
    for d in differences {
        let core = ids.iter().position(|e| *e == d.experiment);
        let (r, rs, f, fs) = match core {
            Some(i) => (Some(reduced[i]), reduced_se[i], full[i], full_se[i]),
            None => (None, None, None, None),
        };
        let difference = match (r, f) {
            (Some(r), Some(f)) => {
                let se = crate::simulation_summary::combined_se(rs, fs);
                resolved += usize::from((f - r).abs() > crate::simulation_summary::RESOLVED_SIGMAS * se);
                difference_text(f - r, se)
            }
            _ => "-".into(),
        };
        let mut row = vec![
            d.experiment.clone(),
            plus_minus(r, rs),
            plus_minus(f, fs),
            difference,
            num(Some(d.second_curve_n[0]), 2),
            num(Some(d.second_curve_n[1]), 2),
            num(Some(d.second_curve_n[1] - d.second_curve_n[0]), 2),
        ];
        for c in &d.per_curve {
            row.push(num(Some(c[0]), 2));
            row.push(num(Some(c[1]), 2));
        }
        t.row(row);
    }
    t.note = format!(
        "Both models run at the same measured speed over the same track and irregularities, and are sampled at the same times. Table 6.2's columns: each model's ensemble average over the second curve's core with its standard error; a difference is resolved where it exceeds 1.96 times the two errors combined ({resolved} of {} here). The other columns are member 0's, sample against sample over each curve from its entry to its exit (the second-curve means there average the whole curve).",
        differences.len()
    );
    t.sources = differences.iter().flat_map(|d| d.sources.clone()).collect();
    t.sources.push(table_6_2.source.clone());
    page.table(&t);
    Ok(())
}

fn table_6_2_section(page: &mut Page, inputs: &Inputs) -> Result<(), StageError> {
    let t = inputs.one("table_6_2")?;
    page.section(
        "table-6-2-section",
        "Table 6.2: second-curve mean lateral force",
        "Per experiment, the mean lateral force on the instrumented wheel over the core of the second curve (R 5.9 m): this campaign's two models (the reduced one of 5.2 and the full 3D one of 5.3), each also at its calibrated friction and flange clearance, lasers and strain gauges, the twin's true value where the campaign has one, and the thesis's three columns for its run of the same direction and speed.",
    );
    let mut html = HtmlTable::new(
        "table-6-2",
        "<b>Table 6.2.</b> Second curve average lateral force (N).",
        &[
            "experiment",
            "direction",
            "speed (m/s)",
            "kind",
            "reduced",
            "full 3D",
            "reduced",
            "full 3D",
            "lasers",
            "gauges",
            "truth",
            "run",
            "simulation",
            "lasers",
            "gauges",
        ],
    );
    // short headers under group labels: the fifteen columns fit a laptop's page
    html.groups = vec![
        (String::new(), 4),
        ("models (N)".into(), 2),
        ("calibrated (N)".into(), 2),
        ("measured (N)".into(), 2),
        ("twin (N)".into(), 1),
        ("the thesis (N)".into(), 4),
    ];
    let (e, d, v, k) = (
        str_column(t, "experiment")?,
        str_column(t, "direction")?,
        f64_column(t, "mean_speed_m_s")?,
        str_column(t, "kind")?,
    );
    // this campaign's columns with their standard errors, printed value ± error
    type WithSe = (Vec<Option<f64>>, Vec<Option<f64>>);
    let with_se: Vec<WithSe> = [
        "simulation",
        "simulation_3d",
        "simulation_calibrated",
        "simulation_3d_calibrated",
        "lasers",
        "strain_gauges",
        "twin_truth",
    ]
    .iter()
    .map(|c| {
        Ok((
            optional_f64_column(t, &format!("{c}_n"))?,
            optional_f64_column(t, &format!("{c}_se_n"))?,
        ))
    })
    .collect::<Result<_, StageError>>()?;
    let cols: Vec<Vec<Option<f64>>> = ["thesis_simulation_n", "thesis_lasers_n", "thesis_strain_gauges_n"]
        .iter()
        .map(|c| optional_f64_column(t, c))
        .collect::<Result<_, _>>()?;
    let thesis = optional_i64_column(t, "thesis_experiment")?;
    for i in 0..e.len() {
        let mut row = vec![e[i].clone(), d[i].clone(), num(Some(v[i]), 2), k[i].clone()];
        row.extend(with_se.iter().map(|(v, e)| plus_minus(v[i], e[i])));
        row.push(thesis[i].map(|n| n.to_string()).unwrap_or_else(|| "-".into()));
        row.extend(cols.iter().map(|c| num(c[i], 2)));
        html.row(row);
    }
    html.sources = vec![t.source.clone()];
    html.note = "Each of this campaign's values with its standard error (value ± error, N). A model's value is its ensemble's average over the members (simulation_run.rs; docs/conventions.md, section 8), the error that average's standard error; a measured value is one run, its error from the run's own samples with their autocorrelation (it also counts the force's response to the track along the curve, which every run at that speed shares, so it is an upper bound on the run-to-run scatter). The thesis prints no uncertainty. Models: the reduced model (5.2) and the full 3D model (5.3) at the params of pipeline.yaml; calibrated: each at its friction and flange clearance identified from the runs (section Calibration); measured: the lasers and the strain gauges (track_run); twin: a twin campaign's true force. The table's shape, as in the thesis: backward runs above forward ones, forward runs falling and backward runs rising with speed. Table 6.2 labels experiment 1 at 1.5 m/s where 6.1.2 gives 1.7 m/s; the rows follow 6.1.2.".into();
    page.table(&html);
    page.end_section();
    Ok(())
}

/// One identified param: (model, target, parameter) -> (value, ci low, ci high, at bound).
struct IdentifiedParam {
    model: String,
    target: String,
    parameter: String,
    value: f64,
    ci: [Option<f64>; 2],
    standard_error: Option<f64>,
    start: f64,
    at_bound: bool,
}

fn read_identified(t: &Table) -> Result<Vec<IdentifiedParam>, StageError> {
    let (model, target, parameter) = (str_column(t, "model")?, str_column(t, "target")?, str_column(t, "parameter")?);
    let (value, low, high, start) = (
        f64_column(t, "value")?,
        optional_f64_column(t, "ci_low")?,
        optional_f64_column(t, "ci_high")?,
        f64_column(t, "start")?,
    );
    let at_bound = bool_column(t, "at_bound")?;
    let standard_error = optional_f64_column(t, "standard_error")?;
    Ok((0..model.len())
        .map(|i| IdentifiedParam {
            model: model[i].clone(),
            target: target[i].clone(),
            parameter: parameter[i].clone(),
            value: value[i],
            ci: [low[i], high[i]],
            standard_error: standard_error[i],
            start: start[i],
            at_bound: at_bound[i],
        })
        .collect())
}

fn model_label(model: &str) -> &str {
    match model {
        "reduced" => "reduced (5.2)",
        "full_3d" => "full 3D (5.3)",
        other => other,
    }
}

fn target_label(target: &str) -> &str {
    match target {
        "runs" => "the campaign's runs",
        "thesis_table_6_2" => "the thesis's Table 6.2",
        other => other,
    }
}

/// A value with its standard error, to 0.01: "17.62 ± 0.05"; the value alone without one.
fn plus_minus(value: Option<f64>, se: Option<f64>) -> String {
    match (value, se) {
        // an error below 0.01 keeps its first digit; a narrow column breaks the line
        // before the ±, never after it
        (Some(v), Some(e)) if e < 0.001 => format!("{} ±\u{a0}<0.001", num(Some(v), 2)),
        (Some(v), Some(e)) if e < 0.01 => format!("{} ±\u{a0}{}", num(Some(v), 2), num(Some(e), 3)),
        (Some(v), Some(e)) => format!("{} ±\u{a0}{}", num(Some(v), 2), num(Some(e), 2)),
        (v, _) => num(v, 2),
    }
}

/// A difference against its combined standard error: "0.39 ± 0.06 (resolved)", or
/// "(within the uncertainty)" where |d| <= 1.96 sigma.
fn difference_text(d: f64, se: f64) -> String {
    let resolved = d.abs() > crate::simulation_summary::RESOLVED_SIGMAS * se;
    format!(
        "{} ±\u{a0}{} {}",
        num(Some(d), 2),
        num(Some(se), 2),
        if resolved { "(resolved)" } else { "(within the uncertainty)" }
    )
}

/// A param in its display units: friction as it is, clearance in mm.
fn param_text(parameter: &str, v: f64) -> String {
    match parameter {
        "flange_clearance_m" => num(Some(v * 1e3), 2),
        _ => num(Some(v), 3),
    }
}

fn calibration_section(page: &mut Page, inputs: &Inputs, track: &TrackContext) -> Result<(), StageError> {
    let (Some(identified), Some(fit)) = (inputs.optional("calibration_identified")?, inputs.optional("calibration_fit")?) else {
        // a pipeline without a calibration draws none; a calibration that did not run
        // in this run says so (Page::guarded)
        if let Some(u) = inputs.unavailable.iter().find(|u| u.stage == "calibration") {
            return Err(StageError::Invalid {
                artifact: "calibration.identified".into(),
                message: format!("the calibration has no result in this run ({})", u.reason),
            });
        }
        return Ok(());
    };
    page.section(
        "calibration",
        "Calibration: friction and flange clearance",
        "The thesis gives neither model's friction coefficient nor its flange clearance. Stage <code>calibration</code> identifies both, for each model, by bounded least squares (the project's Levenberg-Marquardt, Jacobians by finite differences of whole simulations): against the strain-gauge lateral force of every measured run along both curves (target <i>runs</i>, the simulation read as the gauges would read it), and against the six strain-gauge values of the thesis's Table 6.2 (target <i>thesis</i>).",
    );
    let params = read_identified(identified)?;
    let mut t = HtmlTable::new(
        "table-calibration",
        "Identified params with their 95 % intervals (from the ensemble's Jacobian at the optimum; for the runs, the wider of the residuals' autocorrelated scatter and the scatter between the runs).",
        &[
            "model",
            "target",
            "friction",
            "95 % interval",
            "clearance (mm)",
            "95 % interval",
            "start",
        ],
    );
    let mut keys: Vec<(String, String)> = Vec::new();
    for p in &params {
        if !keys.contains(&(p.model.clone(), p.target.clone())) {
            keys.push((p.model.clone(), p.target.clone()));
        }
    }
    let find = |m: &str, tg: &str, param: &str| params.iter().find(|p| p.model == m && p.target == tg && p.parameter == param);
    let interval = |p: Option<&IdentifiedParam>| match p {
        Some(p) if p.at_bound => "at its bound".to_owned(),
        Some(IdentifiedParam {
            ci: [Some(low), Some(high)],
            parameter,
            ..
        }) => format!("{} - {}", param_text(parameter, *low), param_text(parameter, *high)),
        Some(_) => "-".to_owned(),
        None => "not fitted".to_owned(),
    };
    for (m, tg) in &keys {
        let mu = find(m, tg, "friction_coefficient");
        let clearance = find(m, tg, "flange_clearance_m");
        let start = [mu, clearance]
            .iter()
            .flatten()
            .map(|p| param_text(&p.parameter, p.start))
            .collect::<Vec<_>>()
            .join(" / ");
        t.row(vec![
            model_label(m).to_owned(),
            target_label(tg).to_owned(),
            mu.map_or("-".into(), |p| param_text(&p.parameter, p.value)),
            interval(mu),
            clearance.map_or("-".into(), |p| param_text(&p.parameter, p.value)),
            interval(clearance),
            start,
        ]);
    }
    t.note = "Where a descent stops, its point is simulated in five more realisations (a relative change of 1e-12 in the friction). Their scatter weights each residual (a bin where a flange contact starts or ends scatters by newtons between realisations and says little about the params) and is taken off the cost's curvature the differences see; the value is one Gauss-Newton step from the descent's end on that ensemble's cost, whose optimum the descent, on one realisation, can only approach. The runs' intervals are the wider of two, the bins' scatter about the model (with their autocorrelation) and the scatter between the runs (cluster-robust, Student's t on runs - 1 degrees of freedom), which holds each run's chaotic realisation and the biases that differ from run to run; a bias all runs share (the gauges' calibration, the track's geometry) is in none. The rails are the survey's with its noise filtered out (docs/conventions.md 6 and 8). Chaos share: the largest part of the cost's curvature, over the fitted params, that is the realisations' chaos. The thesis's intervals come from its six rows. A value at its bound means the data ask for one beyond the bounds from physics (friction 0.1-0.6, clearance 0.5-4 mm). No interval (-): a singular Jacobian, or a fit that stopped at its start with the cost's gradient beyond its noise (its stop and test, below) and no step on the ensemble's cost within the differences' span: its value is then the start's, not an identified one, and its calibrated simulations are the uncalibrated ones. Start: the simulation stages' default (a fit may be given a coarse start grid: calibration.identified, descent_start).".into();
    t.sources = vec![identified.source.clone()];
    page.table(&t);

    // the fits' costs
    let mut c = HtmlTable::new(
        "table-calibration-fit",
        "Each fit: its residuals, the RMS residual before (at the simulation stages' default values) and after (the ensemble's mean residual at the descent's end), its work, why the descent stopped, and the optimum's test there: the ensemble cost's largest gradient over its noise (from the scatter between runs, or rows), within 2 at an optimum found to the cost's roughness.",
        &[
            "model",
            "target",
            "residuals",
            "RMS before (N)",
            "RMS after (N)",
            "iterations",
            "simulations",
            "stop",
            "gradient / noise",
            "chaos share",
            "intervals",
        ],
    );
    let (gradient_z, at_optimum, method) = (
        optional_f64_column(fit, "gradient_in_noise")?,
        bool_column(fit, "at_optimum")?,
        str_column(fit, "interval_method")?,
    );
    let chaos_share = optional_f64_column(fit, "chaos_share_of_curvature")?;
    let stepped = bool_column(fit, "ensemble_step")?;
    let (fm, ft) = (str_column(fit, "model")?, str_column(fit, "target")?);
    let (n, before, after) = (
        i64_column(fit, "residuals")?,
        f64_column(fit, "rms_before_n")?,
        f64_column(fit, "rms_after_n")?,
    );
    let (iterations, simulations, stop) = (
        i64_column(fit, "iterations")?,
        i64_column(fit, "simulations")?,
        str_column(fit, "stop")?,
    );
    for i in 0..fm.len() {
        c.row(vec![
            model_label(&fm[i]).to_owned(),
            target_label(&ft[i]).to_owned(),
            n[i].to_string(),
            num(Some(before[i]), 2),
            num(Some(after[i]), 2),
            iterations[i].to_string(),
            simulations[i].to_string(),
            stop[i].clone(),
            format!(
                "{} ({})",
                num(gradient_z[i], 2),
                match (at_optimum[i], stepped[i]) {
                    (true, _) => "an optimum",
                    (false, true) => "beyond; the value is the step from there",
                    (false, false) => "beyond: no optimum found",
                }
            ),
            num(chaos_share[i], 2),
            // the ensemble's part, the same in every row, is said once in the note
            method[i].split(ENSEMBLE_METHOD_SEPARATOR).next().unwrap_or_default().to_owned(),
        ]);
    }
    c.note = "Gradient / noise beyond 2: every run pushes the same way at the descent's end. Where the value is the step on the ensemble's cost from there (calibration.fit, ensemble_step), it is that cost's linearised optimum; otherwise the optimum lies further, or the cost's roughness stopped the descent. Every interval is formed on the ensemble's cost at the descent's end (calibration.fit, interval_method): the residuals weighted by their chaos between the realisations.".into();
    c.sources = vec![fit.source.clone()];
    page.table(&c);

    // the thesis's rows under each model
    if let Some(runs) = inputs.optional("calibration_fit_runs")? {
        let (model, target) = (str_column(runs, "model")?, str_column(runs, "target")?);
        let thesis_n = optional_i64_column(runs, "thesis_experiment")?;
        let (direction, speed) = (str_column(runs, "direction")?, f64_column(runs, "mean_speed_m_s")?);
        let (before, after) = (
            optional_f64_column(runs, "second_curve_before_n")?,
            optional_f64_column(runs, "second_curve_after_n")?,
        );
        let (thesis_sim, thesis_gauges) = (
            optional_f64_column(runs, "thesis_simulation_n")?,
            optional_f64_column(runs, "thesis_strain_gauges_n")?,
        );
        let rows: Vec<usize> = (0..model.len()).filter(|&i| target[i] == "thesis_table_6_2").collect();
        if !rows.is_empty() {
            let mut t = HtmlTable::new(
                "table-calibration-thesis",
                "The thesis's six runs under each model, before and after calibrating on its strain-gauge column: second-curve mean lateral force (N).",
                &["model", "run", "direction", "speed (m/s)", "before", "after", "thesis gauges", "thesis simulation", "after / thesis simulation"],
            );
            for &i in &rows {
                let ratio = match (after[i], thesis_sim[i]) {
                    (Some(a), Some(s)) if s != 0.0 => format!("{:+.1} %", (a / s - 1.0) * 100.0),
                    _ => "-".into(),
                };
                t.row(vec![
                    model_label(&model[i]).to_owned(),
                    thesis_n[i].map_or("-".into(), |n| n.to_string()),
                    direction[i].clone(),
                    num(Some(speed[i]), 2),
                    num(before[i], 2),
                    num(after[i], 2),
                    num(thesis_gauges[i], 2),
                    num(thesis_sim[i], 2),
                    ratio,
                ]);
            }
            t.note = "Each run at the measured speed of the campaign's run with its direction and speed (within 0.1 m/s), else on the ramped profile. The last column compares the calibrated model with the thesis's own simulation, which was tuned by its author to parameters the thesis does not give.".into();
            t.sources = vec![runs.source.clone()];
            page.table(&t);
        }
    }

    // a plain sentence
    let mut sentences = Vec::new();
    for (m, tg) in &keys {
        if tg != "thesis_table_6_2" {
            continue;
        }
        if let Some(mu) = find(m, tg, "friction_coefficient") {
            let clearance = find(m, tg, "flange_clearance_m")
                .map(|c| {
                    format!(
                        " and a flange clearance of {} mm{}",
                        param_text(&c.parameter, c.value),
                        if c.at_bound { " (at its bound)" } else { "" }
                    )
                })
                .unwrap_or_default();
            sentences.push(format!(
                "under the {} model, a friction coefficient of {} ({}){clearance}",
                model_label(m),
                param_text(&mu.parameter, mu.value),
                if mu.at_bound {
                    "at its bound".to_owned()
                } else {
                    format!("95 % {}", interval(Some(mu)))
                }
            ));
        }
    }
    if !sentences.is_empty() {
        page.paragraph(&format!(
            "What the thesis's own measurements imply: its strain-gauge column of Table 6.2 asks, {}.",
            sentences.join("; ")
        ));
    }
    if let (Some(reduced), Some(full)) = (
        find("reduced", "runs", "friction_coefficient"),
        find("full_3d", "runs", "friction_coefficient"),
    ) {
        // only identified values are compared: a fit that kept its start has none
        let identified = |p: &IdentifiedParam| p.standard_error.is_some() && !p.at_bound;
        let with_interval = |p: &IdentifiedParam| format!("{} (95 % {})", param_text(&p.parameter, p.value), interval(Some(p)));
        let text = match (identified(reduced), identified(full)) {
            (true, true) => {
                let (a, b) = (reduced.standard_error.unwrap_or(0.0), full.standard_error.unwrap_or(0.0));
                let d = full.value - reduced.value;
                let resolved = d.abs() > crate::simulation_summary::RESOLVED_SIGMAS * (a * a + b * b).sqrt();
                format!(
                    "On this campaign's runs the two models ask for friction {} (reduced) and {} (full 3D): a difference of {} that {} their combined uncertainty.",
                    with_interval(reduced),
                    with_interval(full),
                    num(Some(d), 3),
                    if resolved { "exceeds" } else { "lies within" }
                )
            }
            (r, f) => format!(
                "On this campaign's runs {}: no comparison of the two models' friction is made.",
                [(r, reduced, "reduced"), (f, full, "full 3D")]
                    .iter()
                    .map(|(ok, p, name)| if *ok {
                        format!("the {name} model asks for friction {}", with_interval(p))
                    } else {
                        format!(
                            "the {name} model's fit identified no friction (it kept {} or reached a bound)",
                            param_text(&p.parameter, p.value)
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(", and ")
            ),
        };
        page.paragraph(&format!(
            "{text} On a twin campaign the runs were made by the full 3D model, so its value is the one to hold to the twin's truth (the validation does); the reduced model's offset from it is the reduced model's form error, not a property of the track."
        ));
    }

    // one forward and one backward run, before and after
    let forces = inputs.many_or_none("run_forces");
    let (sim, sim_3d) = (inputs.many_or_none("sim_forces"), inputs.many_or_none("sim_3d_forces"));
    let (cal, cal_3d) = (
        inputs.many_or_none("sim_calibrated_forces"),
        inputs.many_or_none("sim_3d_calibrated_forces"),
    );
    let summaries = inputs.many_or_none("run_summary");
    for wanted in ["forward", "backward"] {
        let Some(id) = summaries.iter().find_map(|t| {
            let d = str_column(t, "direction").ok()?.first().cloned()?;
            let id = str_column(t, "experiment").ok()?.first().cloned()?;
            (d == wanted && (of_experiment(cal, &id).is_some() || of_experiment(cal_3d, &id).is_some())).then_some(id)
        }) else {
            continue;
        };
        let Some(measured) = of_experiment(forces, &id) else {
            continue;
        };
        let gauges: Vec<f64> = optional_f64_column(measured, "lateral_gauges_n")?
            .into_iter()
            .map(|x| x.unwrap_or(f64::NAN))
            .collect();
        let measured_s = f64_column(measured, "s_m")?;
        let mut panels = Vec::new();
        let mut sources = vec![measured];
        for (label, before, after, name_after, colour_after) in [
            (
                "reduced model (N)",
                of_experiment(sim, &id),
                of_experiment(cal, &id),
                "reduced, calibrated",
                colour::SIMULATION,
            ),
            (
                "full 3D model (N)",
                of_experiment(sim_3d, &id),
                of_experiment(cal_3d, &id),
                "full 3D, calibrated",
                colour::SIMULATION_3D,
            ),
        ] {
            let Some(after) = after else { continue };
            let mut series = vec![Series::of("strain gauges", colour::GAUGES, Style::Line, &measured_s, &gauges)];
            if let Some(before) = before {
                series.push(Series::of(
                    "before calibration",
                    colour::INITIAL,
                    Style::Dashed,
                    &f64_column(before, "s_front_m")?,
                    &f64_column(before, "front_left_lateral_n")?,
                ));
                sources.push(before);
            }
            series.push(Series::of(
                name_after,
                colour_after,
                Style::Line,
                &f64_column(after, "s_front_m")?,
                &f64_column(after, "front_left_lateral_n")?,
            ));
            sources.push(after);
            panels.push(panel(label, series));
        }
        if panels.is_empty() {
            continue;
        }
        page.figure(
            &format!("calibration_{id}"),
            &format!("Lateral force on the instrumented wheel, {id} ({wanted}): the strain gauges against each model before and after calibration on the runs."),
            &line_chart("s (m)", panels, &track.curves, SMALL_PANEL_PX + 40),
            &sources,
        )?;
    }
    page.end_section();
    Ok(())
}

fn validation_section(page: &mut Page, inputs: &Inputs) -> Result<(), StageError> {
    let t = inputs.one("checks")?;
    page.section(
        "validation",
        "Validation against the twin's truth",
        "How well each stage recovered what the digital twin put into this campaign: per check the error, its tolerance, pass or fail (the checks of <code>wheelrail validate</code>).",
    );
    let (q, v, b, tol, u, pass) = (
        str_column(t, "quantity")?,
        f64_column(t, "value")?,
        str_column(t, "bound")?,
        f64_column(t, "tolerance")?,
        str_column(t, "unit")?,
        bool_column(t, "pass")?,
    );
    if q.is_empty() {
        page.paragraph("This campaign has no truth (it is not a twin's, or its <code>truth/</code> is gone): there is nothing to check.");
    } else {
        let failed = pass.iter().filter(|p| !**p).count();
        let verdict = if failed == 0 {
            format!("<span class=\"verdict-pass\">All {} checks pass.</span>", q.len())
        } else {
            format!("<span class=\"verdict-fail\">{failed} of {} checks fail.</span>", q.len())
        };
        page.paragraph(&verdict);
        let mut html = HtmlTable::new(
            "table-validation",
            "Every check.",
            &["quantity", "value", "bound", "tolerance", "unit", "result"],
        );
        for i in 0..q.len() {
            let bound = if b[i] == "at_least" { ">=" } else { "<=" };
            html.row(vec![
                q[i].clone(),
                format!("{:.4}", v[i]),
                bound.into(),
                format!("{}", tol[i]),
                u[i].clone(),
                if pass[i] { "pass".into() } else { "FAIL".into() },
            ]);
            if !pass[i] {
                *html.row_class.last_mut().expect("a row") = "fail".into();
            }
        }
        html.sources = vec![t.source.clone()];
        page.table(&html);
    }
    page.end_section();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_figure_numbers_follow_the_thesis() {
        assert_eq!(thesis_figures(Some(1)).normal, Some(20));
        assert_eq!(thesis_figures(Some(3)).normal, Some(26));
        assert_eq!(thesis_figures(Some(4)).normal, Some(42));
        assert_eq!(thesis_figures(Some(6)).normal, Some(48));
        assert_eq!(thesis_figures(Some(3)).velocity, Some(6));
        assert_eq!(thesis_figures(Some(6)).imu_box, Some(30));
        assert!(thesis_figures(None).normal.is_none());
        assert_eq!(crate::api::experiment_of("track_run@exp12.forces"), Some("exp12"));
        assert_eq!(crate::api::experiment_of("geometry_fit.horizontal"), None);
    }
}
