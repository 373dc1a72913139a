# Two entry points (see README "Quick start"); both set themselves up.
.PHONY: demo test bootstrap bench

bootstrap:
	@./scripts/bootstrap.sh

demo: bootstrap
	.venv/bin/python -m cellctl.demo

test: bootstrap
	./scripts/test.sh

bench: bootstrap
	.venv/bin/python bench/boxes.py
