use clap::Parser;

#[tokio::main]
async fn main() -> std::process::ExitCode {
    let config = bi3d_server::config::Config::parse();
    bi3d_server::telemetry::init(config.log_format, &config.log);
    match bi3d_server::run(config).await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("bi3d-server: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
