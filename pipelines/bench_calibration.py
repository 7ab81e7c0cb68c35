"""`bench_calibration` command (not built yet)."""

from pipelines._common import not_yet_available

main = not_yet_available("bench_calibration")

if __name__ == "__main__":
    raise SystemExit(main())
