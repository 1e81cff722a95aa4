from perfcap.cli.main import run

run()
