//! Sizes of one prediction-stream message at 500 vehicles, full and with each subscription filter
//! (docs/hardening.md):  cargo run --release --example stream_sizes
use deeptrack::view::{StreamFilter, StreamQuery};

fn main() -> anyhow::Result<()> {
    let model = deeptrack::model::Model::load("models/deeptrack.onnx".as_ref(), &[1, 8, 32, 64])?;
    let n: usize = std::env::args().nth(1).map_or(Ok(500), |a| a.parse())?;
    let (mut scene, last) = deeptrack::synth::loaded_scene(n, &model.iface);
    let job = scene.snapshot(last);
    let pl = deeptrack::pipeline::Pipeline::new(&Default::default(), &model.iface, None, None);
    let (tick, _) = deeptrack::pipeline::run_job(&model, &job, &pl)?;
    let full = serde_json::to_string(&tick)?.len();
    println!(
        "{} vehicles predicted; full message {:.0} kB",
        tick.predictions.len(),
        full as f64 / 1e3
    );
    let ids: Vec<String> = tick
        .predictions
        .iter()
        .take(20)
        .map(|p| p.id.clone())
        .collect();
    let cases: Vec<(&str, StreamQuery)> = vec![
        (
            "decimals=2",
            StreamQuery {
                decimals: Some(2),
                ..Default::default()
            },
        ),
        (
            "horizons=5,10,15,20,25",
            StreamQuery {
                horizons: Some("5,10,15,20,25".into()),
                ..Default::default()
            },
        ),
        (
            "horizons=5,10,15,20,25&decimals=2",
            StreamQuery {
                horizons: Some("5,10,15,20,25".into()),
                decimals: Some(2),
                ..Default::default()
            },
        ),
        (
            "y_min=0&y_max=150 (a quarter of the section)",
            StreamQuery {
                y_min: Some(0.0),
                y_max: Some(150.0),
                ..Default::default()
            },
        ),
        (
            "ids=<20 vehicles>",
            StreamQuery {
                ids: Some(ids.join(",")),
                ..Default::default()
            },
        ),
    ];
    for (name, q) in cases {
        let f = StreamFilter::parse(&q, model.iface.fut_len).map_err(anyhow::Error::msg)?;
        let len = serde_json::to_string(&f.apply(&tick))?.len();
        println!(
            "  {name:<48} {:>7.1} kB  ({:.1} % of full)",
            len as f64 / 1e3,
            100.0 * len as f64 / full as f64
        );
    }
    Ok(())
}
