# deeptrack: multi-stage build. The runtime image holds the binary, the shipped model and the default
# config, runs as a non-root user and listens on 8080.
#   docker build -t deeptrack .
#   docker build --build-arg RUSTFLAGS="-C target-cpu=native" -t deeptrack:native .   # opt-in
# Targets: the default build is for the baseline of the build host's architecture: x86-64 (SSE2; no
# AVX needed to run) on amd64, ARMv8-A (NEON) on arm64. tract chooses its AVX2/FMA/AVX-512 product
# kernels at run time on x86-64, so the baseline image still uses them where the CPU has them. Only
# amd64 is built and measured here (docker buildx build --platform linux/arm64 builds the same file for
# arm64); docs/benchmarks.md ("The floor") estimates Cortex-A72/A76 cores.
# (target-cpu=native ran the encoders 1.6-2.2x and a 200-vehicle tick 1.1-1.3x faster on the build
# machine, docs/benchmarks.md, but the image then needs that CPU; x86-64-v3 is a wider middle ground:
# AVX2, Haswell and later)
# Pinned: the toolchain of rust-toolchain.toml (and Cargo.toml's rust-version), on the Debian release
# of the runtime image.
FROM rust:1.95.0-slim-bookworm AS build
ARG RUSTFLAGS=""
ENV RUSTFLAGS=${RUSTFLAGS}
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs rust-toolchain.toml ./
COPY src ./src
COPY benches ./benches
RUN cargo build --release --locked --bin deeptrack

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /app deeptrack
WORKDIR /app
COPY --from=build /src/target/release/deeptrack /usr/local/bin/deeptrack
# the dense graph and the split graphs beside it (the daemon runs the split ones when present)
COPY models/deeptrack*.onnx models/
COPY config/default.toml config/default.toml
USER deeptrack
# Inside a container loopback is unreachable, so the daemon serves 0.0.0.0 and needs tokens: without
# any it exits at once and says how to pass them (DEEPTRACK_AUTH_TOKENS or a mounted
# DEEPTRACK_AUTH_TOKENS_FILE). It writes nothing to disk: run it with --read-only.
ENV DEEPTRACK_AUTH_REQUIRE_TOKENS=true
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["/usr/local/bin/deeptrack", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["/usr/local/bin/deeptrack"]
CMD ["serve"]
