use clap::Parser;

fn main() -> std::process::ExitCode {
    let config = bi3d_server::config::Config::parse();
    // before any thread exists (the runtime and ONNX Runtime start below)
    bi3d_server::disable_ort_telemetry();
    bi3d_server::telemetry::init(config.log_format, &config.log);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("bi3d-server: cannot start the async runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    match runtime.block_on(bi3d_server::run(config)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("bi3d-server: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
