"""The docs as a reader follows them: every link and every repository path they name exists, no
path points outside the repository, and the reference pages (the README and docs/*.md) say what
the system is now: no commit hash in their running text (a results table may name the commit it
was measured at), no test count typed in by hand. The history is in docs/experiments/."""

import re

from hmlfd import REPO_ROOT

REFERENCE = [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]
DOCS = [*REFERENCE, *sorted((REPO_ROOT / "docs" / "experiments").glob("*.md"))]
HASH = re.compile(r"(?<![\w/.-])[0-9a-f]{7,40}(?![\w/.-])")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
REPO_PATH = re.compile(r"`((?:hmlfd|scripts|benchmarks|models|diagrams|tests|docs)/[\w./-]*\w)`")


def test_every_link_and_named_file_in_the_docs_exists():
    missing = []
    for doc in DOCS:
        text = doc.read_text()
        for target in LINK.findall(text):
            if not target.startswith(("http://", "https://")) and not (doc.parent / target).exists():
                missing.append(f"{doc.relative_to(REPO_ROOT)}: link {target}")
        for path in REPO_PATH.findall(text):
            if "<" not in path and "*" not in path and not (REPO_ROOT / path).exists():
                missing.append(f"{doc.relative_to(REPO_ROOT)}: `{path}`")
    assert len(DOCS) > 5 and not missing, "\n".join(missing)


def test_no_doc_names_a_path_outside_the_repository():
    outside = [f"{doc.relative_to(REPO_ROOT)}: {m}" for doc in DOCS
               for m in re.findall(r"(?:\.\./shared|/work/|/tmp/|/home/)\S*", doc.read_text())]
    assert not outside, "\n".join(outside)


def test_the_readme_is_a_front_door():
    lines = (REPO_ROOT / "README.md").read_text().splitlines()
    assert len(lines) < 200, f"README.md has {len(lines)} lines; history and design notes go to docs/"
    assert "make demo" in "\n".join(lines[:30]) and "make test" in "\n".join(lines[:30])


def test_reference_pages_carry_no_commit_hash_in_running_text_and_no_typed_test_count():
    found = []
    for doc in REFERENCE:
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            if line.lstrip().startswith("|"):  # a table may name the commit a figure was measured at
                continue
            found += [f"{doc.relative_to(REPO_ROOT)}:{n}: {h}" for h in HASH.findall(line) if not h.isdigit()]
            found += [f"{doc.relative_to(REPO_ROOT)}:{n}: {m}" for m in re.findall(r"\(\d+ tests\)|\d+ tests? pass", line)]
    assert not found, "\n".join(found)
