from pipeline.synth.cli import main

if __name__ == "__main__":  # guarded: spawned render workers import their parent's main
    raise SystemExit(main())
