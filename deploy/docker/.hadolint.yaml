# hadolint configuration for deploy/docker/Dockerfile.* (deploy/check.sh passes it explicitly).
#
# Fail on anything of level "warning" or worse; "info" and "style" findings are printed too. No rule
# is ignored globally: the Dockerfiles pin every apt package they install (only the TensorRT stage
# installs any), pin pip downloads by version and sha256, use exec-form ENTRYPOINT/HEALTHCHECK and
# end on a numeric non-root USER. Should a rule ever need an exception, put an inline
# `# hadolint ignore=DLxxxx` with the reason on the line above the instruction, not here.
failure-threshold: warning

# Base images may only come from Docker Hub (rust, python, debian, nvidia/cuda); DL3026 flags any
# other registry. Images named through a build ARG are not resolved by hadolint.
trustedRegistries:
  - docker.io

# The OCI labels every runtime image carries, with their types (DL3049-DL3058 check them).
label-schema:
  org.opencontainers.image.title: text
  org.opencontainers.image.description: text
  org.opencontainers.image.source: url
  org.opencontainers.image.licenses: spdx
strict-labels: true
