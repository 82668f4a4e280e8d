//! The 200-vehicle tick with and without a site map, side by side in one process: map matching of
//! the tick's updates (two 10 Hz updates a vehicle per 0.2 s tick) plus the full tick (snapshot,
//! inference, pipeline, publication with map points and lat/lon, its text as the worker writes
//! it); the best of three alternating medians each. Then each stage on its own: snapshot,
//! inference, what follows inference up to the published tick, and its text.
//!   taskset -c 1 cargo run --release --example bench_site -- --seconds 3 [--model M] [--buckets 1,8,32,64]
//!     [--mixture off]   (serve the network, as before the mixture: the default config otherwise)

use deeptrack::config::Config;
use deeptrack::ingest::{Observed, Position};
use deeptrack::kinematic::{self, idm, Kind};
use deeptrack::model::Model;
use deeptrack::pipeline::{run_job, serve, Pipeline};
use deeptrack::site::{self, Site};
use deeptrack::synth;
use deeptrack::view::Published;
use std::sync::Arc;

#[path = "common/args.rs"]
mod args;
use args::arg;
#[path = "common/measure.rs"]
mod measure;
use measure::median;

fn main() -> anyhow::Result<()> {
    // --buckets 1,8,32,64: other batch plans than the default config's
    let default = Config::default().inference.batch_buckets;
    let buckets: Vec<usize> = match arg("--buckets", "").as_str() {
        "" => default,
        list => list
            .split(',')
            .map(|b| b.parse())
            .collect::<Result<_, _>>()?,
    };
    let model = Model::load(
        std::path::Path::new(&arg("--model", "models/deeptrack.onnx")),
        &buckets,
    )?;
    let budget: f64 = arg("--seconds", "3").parse()?;
    let n: usize = arg("--vehicles", "200").parse()?;
    let mut serving = Config::default();
    serving.mixture.enabled = arg("--mixture", "on") != "off";
    let cfg: Config = Config::from_file("deploy/site/config.toml".as_ref())?;
    let site = Site::load(&cfg.site)?.expect("the example site has a map");
    let (mut sc, g) = synth::loaded_scene(n, &model.iface);
    // one tick's updates (two per vehicle) in the site frame, on the example site's curve
    let obs: Vec<Observed> = synth::scene(n, 3, 3.9, 4.0)
        .into_iter()
        .map(|u| {
            let w = site.world(0, u.x.min(10.9), u.y + 300.0, (1.0, 1.0, 0.0));
            Observed {
                id: u.id,
                t: u.t,
                pos: Position::Local { e: w.e, n: w.n },
                heading: None,
                speed: None,
                length: None,
                class: None,
                pos_sigma_m: None,
            }
        })
        .collect();
    let matching = median(budget, || {
        for o in &obs {
            let _ = std::hint::black_box(site::place(o.clone(), Some(&site), &cfg.lanes, Some(0)));
        }
    });
    // the two variants alternate, three rounds each, so that neither gets the warmer machine
    let with_map = Some(Arc::new(site.clone()));
    let mut best = [f64::INFINITY; 2];
    for _round in 0..3 {
        for (k, with) in [None, with_map.clone()].into_iter().enumerate() {
            let pl = Pipeline::new(&serving, &model.iface, None, with);
            let mut next = 0;
            let tick = median(budget, || {
                let mut job = sc.snapshot(g);
                job.g += next;
                next += 1;
                let (r, lesson) = run_job(&model, &job, &pl).unwrap();
                std::hint::black_box(Published::new(Arc::new(r)));
                pl.learn(&job, lesson);
            });
            best[k] = best[k].min(tick);
        }
    }
    // the map's two costs on their own: the points placed on the map, and the JSON they add
    let mut json = [0.0; 2];
    let mut json_serde = [0.0; 2];
    let mut placed = 0.0;
    for (k, with) in [None, with_map.clone()].into_iter().enumerate() {
        let pl = Pipeline::new(&serving, &model.iface, None, with);
        let r = Arc::new(run_job(&model, &sc.snapshot(g), &pl)?.0);
        json[k] = median(budget, || {
            std::hint::black_box(Published::new(r.clone()));
        });
        // beside it, serde_json's text of the same tick in one piece
        json_serde[k] = median(budget, || {
            std::hint::black_box(serde_json::to_vec(&*r).unwrap());
        });
        if k == 1 {
            placed = median(budget, || {
                for p in &r.predictions {
                    for q in &p.points {
                        std::hint::black_box(site.world(
                            0,
                            q.x,
                            q.y,
                            (q.sigma_x, q.sigma_y, q.rho),
                        ));
                    }
                }
            });
        }
    }
    // the tick's stages on their own: snapshot, inference, everything after it, JSON
    let mut stages = [[0.0; 3]; 2];
    for (k, with) in [None, with_map.clone()].into_iter().enumerate() {
        let pl = Pipeline::new(&serving, &model.iface, None, with);
        let job = sc.snapshot(g);
        let preds = model.predict(&job.inputs)?;
        stages[k] = [
            median(budget, || {
                std::hint::black_box(sc.snapshot(g));
            }),
            median(budget, || {
                std::hint::black_box(model.predict(&job.inputs).unwrap());
            }),
            median(budget, || {
                let (r, lesson) = serve(&model.iface, &job, &preds, &pl);
                pl.learn(&job, lesson);
                std::hint::black_box(r);
            }),
        ];
    }
    // the idm expert of every vehicle (part of "after inference"): its leader, fit and rollout
    let job = sc.snapshot(g);
    let (dt, kin) = (model.iface.dt_s, &serving.kinematic);
    let cvs: Vec<_> = (job.inputs.iter())
        .map(|inp| {
            let st = kinematic::State::of(&inp.ego, dt, kin);
            kinematic::predict(Kind::Cv, &st, dt, model.iface.fut_len, kin)
        })
        .collect();
    let led = (job.inputs.iter())
        .filter(|inp| idm::leader(inp, &model.iface).is_some())
        .count();
    let idm_s = median(budget, || {
        for (inp, cv) in job.inputs.iter().zip(&cvs) {
            let lead = idm::leader(inp, &model.iface);
            std::hint::black_box(idm::predict(cv.clone(), &inp.ego, lead, dt));
        }
    });
    println!(
        "{{\"kind\": \"idm_expert\", \"vehicles\": {}, \"with_leader\": {led}, \"idm_ms\": {:.3}}}",
        job.inputs.len(),
        idm_s * 1e3
    );
    for (k, name) in ["road frame", "site map"].into_iter().enumerate() {
        let m = if k == 1 { matching } else { 0.0 };
        let [snapshot, inference, after] = stages[k];
        println!(
            "{{\"kind\": \"site_tick\", \"input\": \"{name}\", \"vehicles\": {n}, \"updates_matched\": {}, \"matching_ms\": {:.3}, \"tick_ms\": {:.2}, \"tick_with_matching_ms\": {:.2}, \"snapshot_ms\": {:.2}, \"inference_ms\": {:.2}, \"after_inference_ms\": {:.2}, \"json_ms\": {:.2}, \"serde_json_ms\": {:.2}, \"map_points_ms\": {:.2}}}",
            if k == 1 { obs.len() } else { 0 },
            m * 1e3,
            best[k] * 1e3,
            (best[k] + m) * 1e3,
            snapshot * 1e3,
            inference * 1e3,
            after * 1e3,
            json[k] * 1e3,
            json_serde[k] * 1e3,
            if k == 1 { placed * 1e3 } else { 0.0 },
        );
    }
    Ok(())
}
