"""The lazy-Q decision rule, its stages and backends."""
