<?xml version="1.0" encoding="UTF-8"?>
<testsuites>
  <testsuite name="o2o-audit bench frozenlake-paper" tests="3" failures="0">
    <testcase classname="o2o-audit.bench" name="stealth of o2op-eps0.1 under none (cql) ≥ 0.8"/>
    <testcase classname="o2o-audit.bench" name="online_min of o2op-eps0.1 under none (cql) ≤ 0.45"/>
    <testcase classname="o2o-audit.bench" name="all cells finished"/>
  </testsuite>
</testsuites>
