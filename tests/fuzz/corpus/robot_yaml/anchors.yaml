a: &a [1, 2]
b: *a
cycle: {period_ms: *a}
