//! The command's defaults (`PipelineSettings::default()` resolved against the model's input
//! convention, what `pcam register a.ply b.ply` runs) on the real pairs of `../shared/data`:
//! success at 15° / 0.3 m (bunny: 5° / 1 cm), RE / TE, the reliability verdict and the time per
//! pair. A quick loop for the pipeline; `scripts/accuracy_report.py` is the full report.
//! `cargo run --release --example real_pairs -- [3dmatch|3dlomatch|bunny|lidar|all] [model.safetensors] [f32|bf16] [REFINE] [SEARCH] [FINE] [SENSORS] [REVERSE]`
//! (`-` keeps a default; REFINE: `none`, `icp`, `icp-plane` or `opt` overrides the default refinement; SEARCH: `none`,
//! `yaw`, `full`, `data`, `data-then-full` or `auto` the rotation search; FINE: `on` or `off` the fine stage; SENSORS: `origin`
//! declares each cloud's sensor at its origin, on every set but the bunny, whose scans share the scanner's registered frame (`origin-all` declares it there too); REVERSE: `reverse` adds the reverse check). The set `tsv:FILE`
//! reads pairs from a file of set, name, source path, target path and the 16 row-major values of
//! target_from_source (`scripts/check_pairs.py` writes one). Each line ends with the verdict's reasons.
use nalgebra::{Matrix4, Vector3};
use pcam_core::{Model, PipelineSettings, Point3};
use std::path::Path;
use std::time::Instant;

/// Per set: successes, pairs, seconds per pair, [wrong poses passed, right poses flagged].
type SetTally = (usize, usize, Vec<f64>, [usize; 2]);

struct Pair {
    set: String,
    name: String,
    source: Vec<Point3>,
    target: Vec<Point3>,
    gt: Matrix4<f64>,
}

fn matrix(text: &str) -> Matrix4<f64> {
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|s| s.parse().expect("number"))
        .collect();
    assert_eq!(v.len(), 16, "a 4x4 row-major matrix");
    Matrix4::from_row_slice(&v)
}

/// Rotation error in degrees and translation error of `est` against `gt` (the core's metrics).
fn errors(est: &Matrix4<f64>, gt: &Matrix4<f64>) -> (f64, f64) {
    use pcam_core::metrics::{rotation_error_deg, translation_error};
    (
        rotation_error_deg(
            &est.fixed_view::<3, 3>(0, 0).into_owned(),
            &gt.fixed_view::<3, 3>(0, 0).into_owned(),
        ),
        translation_error(
            &est.fixed_view::<3, 1>(0, 3).into_owned(),
            &gt.fixed_view::<3, 1>(0, 3).into_owned(),
        ),
    )
}

fn read(path: &Path) -> Vec<Point3> {
    pcam_core::io::read_point_cloud(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn tsv(path: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let text = std::fs::read_to_string(path).expect("pairs.tsv");
    let mut lines = text.lines();
    let head: Vec<String> = lines
        .next()
        .expect("header")
        .split('\t')
        .map(String::from)
        .collect();
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split('\t').map(String::from))
                .collect()
        })
        .collect()
}

fn pairs(data: &Path, which: &str) -> Vec<Pair> {
    let mut out = Vec::new();
    // `tsv:FILE`: lines of set, name, source path, target path, 16 row-major values.
    if let Some(file) = which.strip_prefix("tsv:") {
        let text = std::fs::read_to_string(file).expect("pairs file");
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let f: Vec<&str> = line.split('\t').collect();
            out.push(Pair {
                set: f[0].to_string(),
                name: f[1].to_string(),
                source: read(Path::new(f[2])),
                target: read(Path::new(f[3])),
                gt: matrix(f[4]),
            });
        }
        return out;
    }
    if which == "3dmatch" || which == "3dlomatch" || which == "all" {
        let root = data.join("3dmatch");
        for r in tsv(&root.join("pairs.tsv")) {
            let set = match r["benchmark"].as_str() {
                "3DMatch" => "3dmatch",
                _ => "3dlomatch",
            };
            if which != "all" && which != set {
                continue;
            }
            let frag = root.join("fragments").join(&r["scene"]);
            out.push(Pair {
                set: set.into(),
                name: format!("{}->{}", r["src"], r["tgt"]),
                source: read(&frag.join(format!("{}.ply", r["src"]))),
                target: read(&frag.join(format!("{}.ply", r["tgt"]))),
                gt: matrix(&r["T_src_to_tgt_rowmajor_16"]),
            });
        }
    }
    if which == "bunny" || which == "all" {
        let root = data.join("stanford_bunny");
        for r in tsv(&root.join("pairs.tsv")) {
            let overlap: f64 = r["frac_src_within_2mm"].parse().unwrap_or(0.0);
            if overlap < 0.3 {
                continue;
            }
            let scan = |n: &str| read(&root.join("range_scans").join(format!("{n}.ply")));
            out.push(Pair {
                set: "bunny".into(),
                name: format!("{}->{}", r["src"], r["tgt"]),
                source: scan(&r["src"]),
                target: scan(&r["tgt"]),
                gt: matrix(&r["T_src_to_tgt_rowmajor_16"]),
            });
        }
    }
    if which == "lidar" || which == "all" {
        let root = data.join("lidar_pair_koide");
        let text = std::fs::read_to_string(root.join("T_target_source.txt")).expect("gt");
        let gt = matrix(&text);
        let source = read(&root.join("source.ply"));
        let target = read(&root.join("target.ply"));
        for yaw in [0.0f64, 90.0, 180.0] {
            // Target turned about z: the ground truth follows.
            let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw.to_radians());
            let turned: Vec<Point3> = target
                .iter()
                .map(|p| (r * Vector3::from(*p)).into())
                .collect();
            let mut m = Matrix4::identity();
            m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
            out.push(Pair {
                set: "lidar".into(),
                name: format!("yaw {yaw}"),
                source: source.clone(),
                target: turned,
                gt: m * gt,
            });
        }
    }
    out
}

fn main() {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "all".into());
    let model_path = args
        .next()
        .filter(|s| s != "-")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| pcam_suite::repo_root().join("models/pcam-default.safetensors"));
    let precision: pcam_core::Precision = args
        .next()
        .filter(|s| s != "-")
        .map(|s| s.parse().expect("f32 or bf16"))
        .unwrap_or_default();
    let refine: Option<pcam_core::RefineMethod> = args
        .next()
        .filter(|s| s != "-")
        .map(|s| s.parse().expect("none, icp, icp-plane or opt"));
    let rotation_search: Option<pcam_core::RotationSearch> =
        args.next().filter(|s| s != "-").map(|s| {
            s.parse()
                .expect("none, yaw, full, data, data-then-full or auto")
        });
    let fine: Option<bool> = args.next().filter(|s| s != "-").map(|s| match s.as_str() {
        "on" => true,
        "off" => false,
        _ => panic!("FINE is on or off"),
    });
    let (sensors_at_origin, bunny_too) = match args.next().as_deref() {
        None | Some("-") => (false, false),
        Some("origin") => (true, false),
        Some("origin-all") => (true, true),
        Some(other) => panic!("SENSORS is origin, origin-all or -, got {other}"),
    };
    let reverse_check = match args.next().as_deref() {
        None | Some("-") => None,
        Some("reverse") => Some(true),
        Some(other) => panic!("REVERSE is reverse or -, got {other}"),
    };
    let data = pcam_suite::shared_data().expect("../shared/data");
    let model = Model::load(&model_path).expect("model");
    let convention = model.convention().expect("convention");
    println!("{}", pcam_suite::cpu_description());
    let settings = PipelineSettings {
        refine,
        rotation_search,
        fine,
        reverse_check,
        ..PipelineSettings::default()
    };
    let mut by_set: std::collections::BTreeMap<String, SetTally> = Default::default();
    for p in pairs(&data, &which) {
        let pair_settings = PipelineSettings {
            sensors_at_origin: (sensors_at_origin && (bunny_too || p.set != "bunny"))
                .then_some(true),
            ..settings.clone()
        };
        let mut resolved =
            pair_settings.resolve(convention.as_ref(), &p.source, &p.target, "icp_distance");
        resolved.options.precision = precision;
        let clock = Instant::now();
        let r = model.register(&p.source, &p.target, &resolved.options);
        let secs = clock.elapsed().as_secs_f64();
        let entry = by_set.entry(p.set.clone()).or_default();
        entry.1 += 1;
        entry.2.push(secs);
        let Ok(r) = r else {
            println!("{:9} {:28} error {:?}", p.set, p.name, r.err());
            continue;
        };
        let (re_deg, te) = errors(&r.target_from_source.to_homogeneous(), &p.gt);
        let (max_re, max_te) = if p.set == "bunny" {
            (5.0, 0.01)
        } else {
            (15.0, 0.3)
        };
        let success = |re: f64, te: f64| re < max_re && te < max_te;
        let ok = success(re_deg, te);
        let gt_iso = pcam_core::metrics::isometry_from_parts(
            &p.gt.fixed_view::<3, 3>(0, 0).into_owned(),
            &p.gt.fixed_view::<3, 1>(0, 3).into_owned(),
        );
        let fit = |t| {
            pcam_core::metrics::evaluate_registration(&p.source, &p.target, t, r.fitness_distance)
                .map(|q| q.fitness)
                .unwrap_or(f64::NAN)
        };
        let (gt_fit, est_fit) = (fit(&gt_iso), fit(&r.target_from_source));
        // The best-scored candidate that lies within the success thresholds, if any: whether the
        // search found the right pose at all, and how far its score was from the winner's.
        let oracle = r.search.as_ref().map(|s| {
            let mut order: Vec<usize> = (0..s.candidates.len()).collect();
            order.sort_by(|&a, &b| s.candidates[b].score.total_cmp(&s.candidates[a].score));
            let right = order.iter().position(|&i| {
                let m = Matrix4::from_fn(|r, c| s.candidates[i].target_from_source[r][c]);
                let (re, te) = errors(&m, &p.gt);
                success(re, te)
            });
            let text = match right {
                Some(k) => format!(
                    "right candidate rank {k}/{} score {:.3} (best {:.3})",
                    order.len(),
                    s.candidates[order[k]].score,
                    s.candidates[order[0]].score
                ),
                None => format!("no right candidate of {}", order.len()),
            };
            format!(
                "{text}; {} hypotheses{}",
                s.hypotheses,
                if s.stopped_early {
                    " (stopped early)"
                } else {
                    ""
                }
            )
        });
        let reliable = r.reliability.as_ref().is_none_or(|v| v.reliable);
        entry.0 += ok as usize;
        // Flag errors: a wrong pose passed as reliable, a right one flagged.
        if !ok && reliable {
            entry.3[0] += 1;
        }
        if ok && !reliable {
            entry.3[1] += 1;
        }
        let fine_text = r.fine.as_ref().map(|f| {
            format!(
                "fine {} spacing {:.4} fitness {:.3} rmse/d {:.3} plane/d {:.3} ratio {:.1e} sd {:.3}° {:.4} {}",
                if f.applied { "applied" } else { "refused" },
                f.input_spacing,
                f.fitness,
                f.inlier_rmse / f.fitness_distance,
                f.residual_std / f.fitness_distance,
                f.constraint_ratio,
                f.rotation_std_deg
                    .map_or(f64::NAN, |s| s.iter().fold(0.0, |a: f64, b| a.max(*b))),
                f.translation_std
                    .map_or(f64::NAN, |s| s.iter().fold(0.0, |a: f64, b| a.max(*b))),
                f.warnings.join("; ")
            )
        });
        // Each cloud's own points hidden from its origin (more than 3 fitness distances behind
        // the nearest return in their bin): whether the origin looks like a sensor's
        // (docs/decisions.md, the free-space test by default).
        let hidden = |c: &[pcam_core::Point3], deg: f64| {
            let image = pcam_core::geometry::visibility::RangeImage::new(c, deg);
            let margin = 3.0 * r.fitness_distance;
            let (mut hidden, mut seen) = (0usize, 0usize);
            for q in c {
                if let Some(nearest) = image.nearest_return(q) {
                    seen += 1;
                    hidden += ((q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() > nearest + margin)
                        as usize;
                }
            }
            hidden as f64 / seen.max(1) as f64
        };
        let hidden_text = format!(
            "hidden {:.3} {:.3} 2deg {:.3} {:.3}",
            hidden(&p.source, 1.0),
            hidden(&p.target, 1.0),
            hidden(&p.source, 2.0),
            hidden(&p.target, 2.0)
        );
        let reverse_text = r
            .search
            .as_ref()
            .and_then(|s| s.reverse_check.as_ref())
            .map_or("-".to_string(), |c| {
                format!(
                    "{:.2}° {:.2} d",
                    c.rotation_difference_deg.unwrap_or(f64::NAN),
                    c.centroid_shift.unwrap_or(f64::NAN) / r.fitness_distance
                )
            });
        println!(
            "{:9} {:28} {} RE {:7.3} TE {:8.5} fitness {:.2} (raw {:.2}, gt {:.2}) rmse/d {:.3} reliable {:5} {:.2} s | {} | {} | {} | {} | free space {} | reverse {} | {}",
            p.set,
            p.name,
            if ok { "ok  " } else { "FAIL" },
            re_deg,
            te,
            r.fitness,
            est_fit,
            gt_fit,
            r.inlier_rmse / r.fitness_distance,
            reliable,
            secs,
            r.timings
                .iter()
                .map(|(n, t)| format!("{n} {:.0}", t * 1e3))
                .collect::<Vec<_>>()
                .join(", "),
            r.reliability
                .as_ref()
                .map(|v| v.reasons.join("; "))
                .unwrap_or_default(),
            oracle.unwrap_or_default(),
            fine_text.unwrap_or_default(),
            r.free_space_violation
                .map_or("-".to_string(), |v| format!("{v:.3}")),
            reverse_text,
            hidden_text
        );
    }
    for (set, (ok, n, mut secs, flag)) in by_set {
        secs.sort_by(f64::total_cmp);
        println!(
            "{set}: {ok}/{n} ok, median {:.2} s/pair; wrong passed {} / right flagged {}",
            secs[secs.len() / 2],
            flag[0],
            flag[1]
        );
    }
}
