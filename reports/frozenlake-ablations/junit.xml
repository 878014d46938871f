<?xml version="1.0" encoding="UTF-8"?>
<testsuites>
  <testsuite name="o2o-audit bench frozenlake-ablations" tests="1" failures="0">
    <testcase classname="o2o-audit.bench" name="all cells finished"/>
  </testsuite>
</testsuites>
