use clap::Parser;

fn main() -> std::process::ExitCode {
    let config = bi3d_server::config::Config::parse();
    // first, before any thread exists: it may execute the server again with malloc's tunables
    bi3d_server::memory::tune_malloc(config.malloc_tuning);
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
    let result = runtime.block_on(bi3d_server::run(config));
    // a model load abandoned by SIGTERM may still be running on a blocking thread: do not wait for it
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("bi3d-server: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
